# The base's actors Deployment claims ids over liveliness (--id auto), which the ACL does not grant and a
# per-id credential cannot follow: actors.yaml replaces it with a StatefulSet.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: asrse3-actor
$patch: delete
