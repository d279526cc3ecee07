# Secure-profile actors: a StatefulSet, so that actor N is pod asrse3-actor-N and authenticates as user
# actor-N (role default) with the files actor-N.* of the Secret asrse3-credentials-actor. Scale with
# kubectl scale statefulset/asrse3-actor --replicas=N; ids 0..N-1 need credentials and entries in the
# router's policy (asrse3 certs --actors N, then update the Secrets and restart the router).
# A restarted pod keeps its id and takes a new, larger incarnation (Unix time in ms).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: asrse3-actor
  labels: {app.kubernetes.io/component: actor}
spec:
  serviceName: asrse3-actor
  replicas: 2
  podManagementPolicy: Parallel  # actors are independent: start and stop them all at once
  selector:
    matchLabels: {app.kubernetes.io/component: actor}
  template:
    metadata:
      labels: {app.kubernetes.io/component: actor}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      terminationGracePeriodSeconds: 30  # the actor flushes its outbox (up to 10 s) on SIGTERM
      containers:
        - name: actor
          image: asrse3
          command: ["/bin/sh", "-c"]
          args:  # the id is the pod ordinal: the hostname of a StatefulSet pod is <name>-<ordinal>
            - exec asrse3 actor --config /etc/asrse3/config/config.yaml --id "${HOSTNAME##*-}" --incarnation auto
          resources:
            requests: {cpu: "1", memory: 1Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: config, mountPath: /etc/asrse3/config, readOnly: true}
            - {name: credentials, mountPath: /etc/asrse3/credentials, readOnly: true}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: config
          configMap: {name: asrse3-config}
        - name: credentials
          secret: {secretName: asrse3-credentials-actor, defaultMode: 0440}
        - name: tmp
          emptyDir: {}
---
# The StatefulSet's governing Service (headless; nothing connects to an actor).
apiVersion: v1
kind: Service
metadata:
  name: asrse3-actor
  labels: {app.kubernetes.io/component: actor}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/component: actor}
