# Secure-profile actors: one StatefulSet of one pod per actor id, so that each pod mounts only its own
# credential: actor N runs `--id N` as user actor-N with the Secret asrse3-credentials-actor-N (a pod template
# cannot mount a per-ordinal Secret, and one Secret holding every actor's files would let one pod act as every
# id: issue 23). To add actor N: `asrse3 certs --actors N+1`, its Secret (docs/cluster.md), a copy of one
# block below with its three N's changed, and the router restarted with the new policy.
# A restarted pod keeps its id and takes a new, larger incarnation (Unix time in ms).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: asrse3-actor-0
  labels: {app.kubernetes.io/component: actor}
spec:
  serviceName: asrse3-actor
  replicas: 1  # at most one process per actor id
  selector:
    matchLabels: {app.kubernetes.io/component: actor, asrse3/actor-id: "0"}
  template:
    metadata:
      labels: {app.kubernetes.io/component: actor, asrse3/actor-id: "0"}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      terminationGracePeriodSeconds: 30  # the actor flushes its outbox (up to 10 s) on SIGTERM
      containers:
        - name: actor
          image: asrse3
          command: ["asrse3", "actor", "--config", "/etc/asrse3/config/config.yaml", "--id", "0",
                    "--incarnation", "auto"]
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
          secret: {secretName: asrse3-credentials-actor-0, defaultMode: 0440}
        - name: tmp
          emptyDir: {}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: asrse3-actor-1
  labels: {app.kubernetes.io/component: actor}
spec:
  serviceName: asrse3-actor
  replicas: 1  # at most one process per actor id
  selector:
    matchLabels: {app.kubernetes.io/component: actor, asrse3/actor-id: "1"}
  template:
    metadata:
      labels: {app.kubernetes.io/component: actor, asrse3/actor-id: "1"}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      terminationGracePeriodSeconds: 30  # the actor flushes its outbox (up to 10 s) on SIGTERM
      containers:
        - name: actor
          image: asrse3
          command: ["asrse3", "actor", "--config", "/etc/asrse3/config/config.yaml", "--id", "1",
                    "--incarnation", "auto"]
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
          secret: {secretName: asrse3-credentials-actor-1, defaultMode: 0440}
        - name: tmp
          emptyDir: {}
---
# The actors' governing Service (headless; nothing connects to an actor).
apiVersion: v1
kind: Service
metadata:
  name: asrse3-actor
  labels: {app.kubernetes.io/component: actor}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/component: actor}
