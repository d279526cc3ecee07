# The learner: one replica (Recreate: never two writers of the checkpoint volume). A restarted pod resumes
# from <run dir>/learner.ckpt on its volume. The gpu overlay asks for an nvidia.com/gpu.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: asrse3-learner
  labels: {app.kubernetes.io/component: learner}
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests: {storage: 10Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: asrse3-learner
  labels: {app.kubernetes.io/component: learner}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/component: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/component: learner}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      terminationGracePeriodSeconds: 60
      containers:
        - name: learner
          image: asrse3
          command: ["/bin/sh", "-c"]
          args:
            - |
              if [ -f /var/lib/asrse3/run/learner.ckpt ]; then set -- --resume /var/lib/asrse3/run/learner.ckpt; fi
              exec asrse3 learner --config /etc/asrse3/config/config.yaml --run-dir /var/lib/asrse3/run "$@"
          resources:
            requests: {cpu: "2", memory: 4Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: run, mountPath: /var/lib/asrse3/run}
            - {name: config, mountPath: /etc/asrse3/config, readOnly: true}
            - {name: credentials, mountPath: /etc/asrse3/credentials, readOnly: true}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: run
          persistentVolumeClaim: {claimName: asrse3-learner}
        - name: config
          configMap: {name: asrse3-config}
        - name: credentials
          secret: {secretName: asrse3-credentials-learner, optional: true, defaultMode: 0440}
        - name: tmp
          emptyDir: {}
