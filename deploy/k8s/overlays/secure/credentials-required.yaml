# A pod whose role's Secret is missing does not start (an event names the Secret) instead of failing to
# authenticate.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: asrse3-router
spec:
  template:
    spec:
      volumes:
        - name: credentials
          secret: {optional: false}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: asrse3-replay
spec:
  template:
    spec:
      volumes:
        - name: credentials
          secret: {optional: false}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: asrse3-learner
spec:
  template:
    spec:
      volumes:
        - name: credentials
          secret: {optional: false}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: asrse3-inference
spec:
  template:
    spec:
      volumes:
        - name: credentials
          secret: {optional: false}
