# The perturber (G_φ): gRPC only, no shared memory. It advertises the Service name, which the
# coordinator hands to every actor in its heartbeats.
apiVersion: batch/v1
kind: Job
metadata:
  name: tpsp-perturber
  namespace: tpsp
  labels: {app.kubernetes.io/name: tpsp-perturber, app.kubernetes.io/part-of: tpsp}
spec:
  # A finite run: the Job completes when every container of its pod has exited 0 (they do
  # when the coordinator says `stop` at run.env_steps); a container that fails is restarted in
  # place (restartPolicy OnFailure), so the pod and its shared memory survive it.
  backoffLimit: 100
  template:
    metadata:
      labels: {app.kubernetes.io/name: tpsp-perturber, app.kubernetes.io/part-of: tpsp}
    spec:
      restartPolicy: OnFailure
      # The perturber installs no signal handler; as PID 1 it would ignore SIGINT/SIGTERM until
      # the grace period ends. With a shared process namespace the pause container is PID 1.
      shareProcessNamespace: true
      nodeSelector: {tpsp.io/node: "0"}
      containers:
        - name: perturber
          image: tpsp:local
          imagePullPolicy: Never
          command: [perturber, --coordinator, "http://tpsp-coordinator:50061", --name, perturber-0,
                 --addr, "0.0.0.0:50062", --advertise, "http://tpsp-perturber:50062",
                 --run-dir, /runs/tpsp_cluster]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          ports:
            - {name: grpc, containerPort: 50062}
          readinessProbe:
            grpc: {port: 50062}
            periodSeconds: 5
          resources:
            requests: {cpu: "2", memory: 2Gi}
          volumeMounts:
            - {name: runs, mountPath: /runs}
      volumes:
        - name: runs
          persistentVolumeClaim: {claimName: tpsp-runs}
---
apiVersion: v1
kind: Service
metadata:
  name: tpsp-perturber
  namespace: tpsp
  labels: {app.kubernetes.io/name: tpsp-perturber, app.kubernetes.io/part-of: tpsp}
spec:
  selector: {app.kubernetes.io/name: tpsp-perturber}
  ports:
    - {name: grpc, port: 50062, targetPort: grpc, appProtocol: grpc}
