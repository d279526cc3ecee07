apiVersion: apps/v1
kind: Deployment
metadata:
  name: asrse3-learner
spec:
  template:
    spec:
      containers:
        - name: learner
          resources:
            requests: {cpu: "4", memory: 8Gi}
            limits: {memory: 16Gi}
