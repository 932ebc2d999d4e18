# TPSP on Kubernetes, 2 nodes × 8 GPUs (ARCHITECTURE §11; deploy/topologies/cluster_16gpu.toml).
# Apply in order: kubectl apply -f deploy/k8s/
apiVersion: v1
kind: Namespace
metadata:
  name: tpsp
  labels:
    app.kubernetes.io/part-of: tpsp
