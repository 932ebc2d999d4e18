# The coordinator serves only (`up --serve-only`): it spawns nothing and admits the workers that
# the Jobs below start. Every role is a Job, since a run is finite: when run.env_steps is
# reached the coordinator tells every worker `stop`, waits for them to leave (up to 30 s),
# evaluates and exits 0, and each Job completes (a Deployment would restart it, and the restarted
# coordinator would refuse the run directory: a crash loop). The Service selects the Job's pod
# by its label.
apiVersion: batch/v1
kind: Job
metadata:
  name: tpsp-coordinator
  namespace: tpsp
  labels: {app.kubernetes.io/name: tpsp-coordinator, app.kubernetes.io/part-of: tpsp}
spec:
  # A failed coordinator is not retried: a new one would find metrics.csv and refuse the run
  # directory; continue it by hand with `coordinator up --resume` (see deploy/README.md).
  backoffLimit: 0
  template:
    metadata:
      labels: {app.kubernetes.io/name: tpsp-coordinator, app.kubernetes.io/part-of: tpsp}
    spec:
      restartPolicy: Never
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
          # --topology: the run starts once the learner, the perturber and the 16 actors of
          # cluster_16gpu have joined (or after its quorum timeout, starting with whoever has,
          # and naming who is missing); `coordinator stats` shows each worker's host and transport.
          command: [coordinator, up, --serve-only, --topology, /configs/topology.toml, --addr, "0.0.0.0:50061",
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
