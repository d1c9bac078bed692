# The shared store: bakes, input copies and cached frames, reached by every API node and worker
# (ReadWriteMany: NFS, CephFS, EFS or the like).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: hairbake-store
  labels:
    app.kubernetes.io/name: hairbake
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 100Gi
