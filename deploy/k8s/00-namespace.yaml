# TPSP on Kubernetes, 2 nodes × 8 GPUs (ARCHITECTURE §11; deploy/topologies/cluster_16gpu.toml).
# Apply in order: kubectl apply -f deploy/k8s/
apiVersion: v1
kind: Namespace
metadata:
  name: tpsp
  labels:
    app.kubernetes.io/part-of: tpsp
# The run's bearer token (optional: every container reads it as TPSP_TOKEN from this Secret,
# and runs without one when it is absent). Create it before the workloads, for example:
#   kubectl -n tpsp create secret generic tpsp-token --from-literal=token="$(openssl rand -hex 16)"
# The token is never written to config.toml or sent in a JoinReply.
