# The run directory (/runs/<name>): the coordinator writes metrics.csv, buffer.jsonl, plots and
# eval/ and reads the learner's checkpoints for the final evaluation; the learner writes
# checkpoints/; the perturber writes G_φ checkpoints and perturber.csv. These pods run on
# different nodes, so the volume must be ReadWriteMany (NFS, CephFS, a cloud file share).
# Set storageClassName to such a class on your cluster.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: tpsp-runs
  namespace: tpsp
  labels:
    app.kubernetes.io/part-of: tpsp
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 50Gi
