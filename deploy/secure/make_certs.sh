#!/usr/bin/env bash
# The secure profile's certificates and secrets with the openssl command line (docs/security.md): the same
# files as `asrse3 certs`, for a host without the Python `cryptography` package.
#
#   deploy/secure/make_certs.sh OUT_DIR ROUTER_HOSTS [USER ...]
#
# ROUTER_HOSTS: comma-separated DNS names / IP addresses the router is reached at (e.g. localhost,10.0.0.5).
# USERS default to replay learner operator inference actor-0 actor-1. Writes ca.pem/ca.key, router.pem/.key,
# <user>.pem/.key (CN = user, for mutual TLS), <user>.password, users.txt (the router's dictionary) and
# router.json5 from deploy/secure/router.json5 (its access-control policy covers actors 0 and 1 of any run;
# for other actor ids write router.json5 with `asrse3 certs --actor-ids ...`). Secrets are created 0600.
set -euo pipefail
[ $# -ge 2 ] || { echo "usage: $0 OUT_DIR ROUTER_HOSTS [USER ...]" >&2; exit 2; }
here="$(cd "$(dirname "$0")" && pwd)"
out="$1"; hosts="$2"; shift 2
users=("$@")
[ ${#users[@]} -gt 0 ] || users=(replay learner operator inference actor-0 actor-1)
command -v openssl >/dev/null || { echo "$0: openssl is missing (apt-get install openssl)" >&2; exit 1; }
umask 077
mkdir -p "$out"
out="$(cd "$out" && pwd)"
days=825
newkey=(-newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes)

openssl req -x509 "${newkey[@]}" -keyout "$out/ca.key" -out "$out/ca.pem" -days "$days" -subj "/CN=asrse3-ca" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null

sign() {  # sign NAME SUBJECT_ALT_NAMES
  local name="$1" san="$2" ext
  ext="$(mktemp)"
  printf 'basicConstraints=critical,CA:FALSE\nsubjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\n' "$san" >"$ext"
  openssl req "${newkey[@]}" -keyout "$out/$name.key" -out "$out/$name.csr" -subj "/CN=$name" 2>/dev/null
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -days "$days" \
    -set_serial "0x$(openssl rand -hex 16)" -extfile "$ext" -out "$out/$name.pem" 2>/dev/null
  rm -f "$out/$name.csr" "$ext"
  chmod 644 "$out/$name.pem"
}

san=""
IFS=',' read -ra names <<<"$hosts"
for h in "${names[@]}"; do
  if [[ "$h" =~ ^[0-9.]+$ || "$h" == *:* ]]; then san+="IP:$h,"; else san+="DNS:$h,"; fi
done
sign router "${san%,}"
: >"$out/users.txt"
for user in "${users[@]}"; do
  sign "$user" "DNS:$user"
  password="$(openssl rand -base64 24 | tr '+/' '-_' | tr -d '=\n')"
  printf '%s\n' "$password" >"$out/$user.password"
  printf '%s:%s\n' "$user" "$password" >>"$out/users.txt"
done
chmod 644 "$out/ca.pem"
sed "s#SECRETS_DIR#$out#g" "$here/router.json5" >"$out/router.json5"
chmod 644 "$out/router.json5"
echo "make_certs.sh: CA, router and ${#users[@]} user certificates and passwords in $out"
