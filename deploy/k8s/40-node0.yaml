# Node 0 of 2 (ARCHITECTURE §11): one pod holding the learner and actors 0–7, one per GPU, which
# hand it trajectory chunks over iceoryx2 in the pod's shared memory (the emptyDir volumes at
# /dev/shm and /tmp/iceoryx2, mounted in every container). The learner also serves the
# trajectory relay (tpsp.v1.TrajectoryRelay, port 50063, Service tpsp-learner-relay at the end of
# this file) for node 1's actors. Label the node first:
#   kubectl label node <node-0> tpsp.io/node=0
# The coordinator and the perturber (their own Jobs) are placed on this node too.
#
# What the image does today: actors and the learner run on CPU (candle's `cuda` feature is not
# built), so `nvidia.com/gpu: 1` only reserves a GPU per actor for the planned CUDA build;
# remove the limits to run on a CPU-only cluster. Kubelet restarts a container that fails, with
# backoff, inside the same pod (restartPolicy OnFailure), so shared memory survives a worker
# restart; one pod only (a Job's parallelism is 1 unless set).
apiVersion: batch/v1
kind: Job
metadata:
  name: tpsp-node0
  namespace: tpsp
  labels: {app.kubernetes.io/name: tpsp-node0, app.kubernetes.io/part-of: tpsp}
spec:
  # A finite run: the Job completes when every container of its pod has exited 0 (they do
  # when the coordinator says `stop` at run.env_steps); a container that fails is restarted in
  # place (restartPolicy OnFailure), so the pod and its shared memory survive it.
  backoffLimit: 100
  template:
    metadata:
      labels: {app.kubernetes.io/name: tpsp-node0, app.kubernetes.io/part-of: tpsp}
    spec:
      restartPolicy: OnFailure
      nodeSelector: {tpsp.io/node: "0"}
      terminationGracePeriodSeconds: 60
      containers:
        - name: learner
          image: tpsp:local
          imagePullPolicy: Never
          # The trajectory relay (learner.relay_addr in 10-config.yaml) for node 1's actors, by
          # the name of the Service below.
          command: [learner, --coordinator, "http://tpsp-coordinator:50061", --name, learner-0,
                    --run-dir, /runs/tpsp_cluster, --relay-advertise, "http://tpsp-learner-relay:50063"]
          ports:
            - {name: relay, containerPort: 50063}
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "8", memory: 16Gi}
          volumeMounts:
            - {name: dshm, mountPath: /dev/shm}
            - {name: iox2, mountPath: /tmp/iceoryx2}
            - {name: runs, mountPath: /runs}
        - name: actor-0
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-0, --id, "0"]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
          volumeMounts:
            - {name: dshm, mountPath: /dev/shm}
            - {name: iox2, mountPath: /tmp/iceoryx2}
        - name: actor-1
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-1, --id, "1"]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
          volumeMounts:
            - {name: dshm, mountPath: /dev/shm}
            - {name: iox2, mountPath: /tmp/iceoryx2}
        - name: actor-2
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-2, --id, "2"]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
          volumeMounts:
            - {name: dshm, mountPath: /dev/shm}
            - {name: iox2, mountPath: /tmp/iceoryx2}
        - name: actor-3
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-3, --id, "3"]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
          volumeMounts:
            - {name: dshm, mountPath: /dev/shm}
            - {name: iox2, mountPath: /tmp/iceoryx2}
        - name: actor-4
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-4, --id, "4"]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
          volumeMounts:
            - {name: dshm, mountPath: /dev/shm}
            - {name: iox2, mountPath: /tmp/iceoryx2}
        - name: actor-5
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-5, --id, "5"]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
          volumeMounts:
            - {name: dshm, mountPath: /dev/shm}
            - {name: iox2, mountPath: /tmp/iceoryx2}
        - name: actor-6
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-6, --id, "6"]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
          volumeMounts:
            - {name: dshm, mountPath: /dev/shm}
            - {name: iox2, mountPath: /tmp/iceoryx2}
        - name: actor-7
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-7, --id, "7"]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
          volumeMounts:
            - {name: dshm, mountPath: /dev/shm}
            - {name: iox2, mountPath: /tmp/iceoryx2}
      volumes:
        # /dev/shm for iceoryx2's segments, shared by every container of this pod. Each actor
        # preallocates ~7 chunks of (65·200·998·4 B ≈ 52 MB) at cluster_16gpu: ~2.9 GB for 8.
        - name: dshm
          emptyDir: {medium: Memory, sizeLimit: 8Gi}
        # iceoryx2's root path (node liveness file locks, service and node descriptions).
        - name: iox2
          emptyDir: {medium: Memory, sizeLimit: 64Mi}
        - name: runs
          persistentVolumeClaim: {claimName: tpsp-runs}
---
# The learner's trajectory relay, for actors on other nodes (41-node1.yaml, `--transport grpc`).
apiVersion: v1
kind: Service
metadata:
  name: tpsp-learner-relay
  namespace: tpsp
  labels: {app.kubernetes.io/name: tpsp-learner-relay, app.kubernetes.io/part-of: tpsp}
spec:
  selector: {app.kubernetes.io/name: tpsp-node0}
  ports:
    - {name: relay, port: 50063, targetPort: relay, appProtocol: grpc}
