# Actors: scale with `kubectl scale deployment/asrse3-actor --replicas=N`. Each pod claims the lowest free
# actor id over Zenoh liveliness and takes the Unix time in ms as its incarnation (common/identity.py), so
# pods join and leave at any time with no supervisor.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: asrse3-actor
  labels: {app.kubernetes.io/component: actor}
spec:
  replicas: 2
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
          command: ["asrse3", "actor"]
          args: ["--config", "/etc/asrse3/config/config.yaml", "--id", "auto", "--incarnation", "auto"]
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
          secret: {secretName: asrse3-credentials-actor, optional: true, defaultMode: 0440}
        - name: tmp
          emptyDir: {}
