# The replay: expert and self-play tables with a durable segment log on its own PersistentVolumeClaim.
# The init container makes the expert dataset on that volume the first time (asrse3 expert resumes and
# returns at once when the file is complete).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: asrse3-replay
  labels: {app.kubernetes.io/component: replay}
spec:
  serviceName: asrse3-replay
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/component: replay}
  template:
    metadata:
      labels: {app.kubernetes.io/component: replay}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      terminationGracePeriodSeconds: 60
      initContainers:
        - name: expert
          image: asrse3
          command: ["asrse3", "expert"]
          args: ["--config", "/etc/asrse3/config/config.yaml", "--out", "/var/lib/asrse3/replay/expert/2s-xyt-2000.expert"]
          resources:
            requests: {cpu: "1", memory: 1Gi}
          securityContext: &restricted
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts: &mounts
            - {name: data, mountPath: /var/lib/asrse3/replay}
            - {name: config, mountPath: /etc/asrse3/config, readOnly: true}
            - {name: credentials, mountPath: /etc/asrse3/credentials, readOnly: true}
            - {name: tmp, mountPath: /tmp}
      containers:
        - name: replay
          image: asrse3
          command: ["asrse3", "replay"]
          # the episode records (episodes.csv) live on the replay's volume, beside its log
          args: ["--config", "/etc/asrse3/config/config.yaml", "--run-dir", "/var/lib/asrse3/replay/run"]
          resources:
            requests: {cpu: "1", memory: 4Gi}
          securityContext: *restricted
          volumeMounts: *mounts
      volumes:
        - name: config
          configMap: {name: asrse3-config}
        - name: credentials
          secret: {secretName: asrse3-credentials-replay, optional: true, defaultMode: 0440}
        - name: tmp
          emptyDir: {}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests: {storage: 20Gi}
---
# The StatefulSet's governing Service (headless; nothing connects to the replay directly).
apiVersion: v1
kind: Service
metadata:
  name: asrse3-replay
  labels: {app.kubernetes.io/component: replay}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/component: replay}
