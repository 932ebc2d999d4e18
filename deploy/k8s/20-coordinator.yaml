# The coordinator serves only (`up --serve-only`): it spawns nothing and admits the workers that
# the Deployments below start. One replica; Recreate, because a second coordinator on the same
# run directory would be a second run.
#
# Finite runs: when run.env_steps is reached the coordinator evaluates and exits 0, and a
# Deployment restarts it; the restarted one finds metrics.csv and refuses to start ("already
# holds a run"), i.e. CrashLoopBackOff. Scale the namespace's Deployments to 0 (or delete the
# namespace) once `kubectl -n tpsp logs deploy/tpsp-coordinator` shows "finished".
apiVersion: apps/v1
kind: Deployment
metadata:
  name: tpsp-coordinator
  namespace: tpsp
  labels: {app.kubernetes.io/name: tpsp-coordinator, app.kubernetes.io/part-of: tpsp}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: tpsp-coordinator}
  template:
    metadata:
      labels: {app.kubernetes.io/name: tpsp-coordinator, app.kubernetes.io/part-of: tpsp}
    spec:
      # Stopping: the coordinator stops gracefully (final metrics row and plots; no
      # evaluation after an interrupt) on
      # SIGINT, the image's STOPSIGNAL, which containerd and CRI-O send. With a shared process
      # namespace the pause container is PID 1, so a plain SIGTERM still ends the coordinator
      # at once instead of being ignored by a PID 1 without a handler.
      shareProcessNamespace: true
      terminationGracePeriodSeconds: 60
      nodeSelector: {tpsp.io/node: "0"}
      containers:
        - name: coordinator
          image: tpsp:local
          imagePullPolicy: Never
          command: [coordinator, up, --serve-only, --addr, "0.0.0.0:50061",
                 --config, /configs/cluster.toml, --run-dir, /runs/tpsp_cluster]
          env:
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          ports:
            - {name: grpc, containerPort: 50061}
          readinessProbe:
            grpc: {port: 50061}
            periodSeconds: 5
          resources:
            requests: {cpu: "1", memory: 1Gi}
          volumeMounts:
            - {name: config, mountPath: /configs, readOnly: true}
            - {name: runs, mountPath: /runs}
      volumes:
        - name: config
          configMap: {name: tpsp-config}
        - name: runs
          persistentVolumeClaim: {claimName: tpsp-runs}
---
apiVersion: v1
kind: Service
metadata:
  name: tpsp-coordinator
  namespace: tpsp
  labels: {app.kubernetes.io/name: tpsp-coordinator, app.kubernetes.io/part-of: tpsp}
spec:
  selector: {app.kubernetes.io/name: tpsp-coordinator}
  ports:
    - {name: grpc, port: 50061, targetPort: grpc, appProtocol: grpc}
