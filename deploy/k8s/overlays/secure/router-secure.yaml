# The router listens on TLS only with mutual TLS, the user/password dictionary and the access-control policy
# of router.json5 (asrse3 certs --config-dir /etc/asrse3/credentials: its file paths are the Secret's mount).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: asrse3-router
spec:
  template:
    spec:
      containers:
        - name: router
          args: ["--zenoh-config", "/etc/asrse3/credentials/router.json5"]
