# The Zenoh router every role connects to (client mode) through the Service asrse3-router:7447.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: asrse3-router
  labels: {app.kubernetes.io/component: router}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/component: router}
  template:
    metadata:
      labels: {app.kubernetes.io/component: router}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001}
      containers:
        - name: router
          image: asrse3
          command: ["asrse3", "router"]
          args: ["--listen", "tcp/$(POD_IP):7447"]
          env:
            - name: POD_IP
              valueFrom: {fieldRef: {fieldPath: status.podIP}}
          ports:
            - {name: zenoh, containerPort: 7447}
          readinessProbe:
            tcpSocket: {port: zenoh}
            periodSeconds: 5
          resources:
            requests: {cpu: 500m, memory: 256Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: credentials, mountPath: /etc/asrse3/credentials, readOnly: true}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: credentials
          secret: {secretName: asrse3-credentials-router, optional: true, defaultMode: 0440}
        - name: tmp
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: asrse3-router
  labels: {app.kubernetes.io/component: router}
spec:
  selector: {app.kubernetes.io/component: router}
  ports:
    - {name: zenoh, port: 7447, targetPort: zenoh}
