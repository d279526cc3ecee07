# Central inference (docs/inference.md): servers that batch the remote actors' requests on a GPU. A
# StatefulSet so that each server has a fixed id, its pod ordinal (asrse3-inference-0 serves act/0, ...);
# more servers: kubectl scale statefulset/asrse3-inference --replicas=N (one GPU each; actors spread over
# the live servers and fail over when one goes). They take weights from the learner's broadcast.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: asrse3-inference
  labels: {app.kubernetes.io/component: inference}
spec:
  serviceName: asrse3-inference
  replicas: 1
  podManagementPolicy: Parallel
  selector:
    matchLabels: {app.kubernetes.io/component: inference}
  template:
    metadata:
      labels: {app.kubernetes.io/component: inference}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      terminationGracePeriodSeconds: 15  # no state: it answers what it holds and exits
      tolerations:
        - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
      containers:
        - name: inference
          image: asrse3
          command: ["/bin/sh", "-c"]
          args:  # the id is the pod ordinal: the hostname of a StatefulSet pod is <name>-<ordinal>
            - exec asrse3 inference --config /etc/asrse3/config/config.yaml --id "${HOSTNAME##*-}"
          env:
            - {name: NVIDIA_DRIVER_CAPABILITIES, value: "compute,utility"}
          resources:
            requests: {cpu: "2", memory: 8Gi}
            limits: {nvidia.com/gpu: 1, memory: 16Gi}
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
          secret: {secretName: asrse3-credentials-inference, optional: true, defaultMode: 0440}
        - name: tmp
          emptyDir: {}
---
# The StatefulSet's governing Service (headless; actors reach the servers through the router, not directly).
apiVersion: v1
kind: Service
metadata:
  name: asrse3-inference
  labels: {app.kubernetes.io/component: inference}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/component: inference}
