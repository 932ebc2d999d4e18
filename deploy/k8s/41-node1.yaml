# Node 1 of 2 (ARCHITECTURE §11): actors 8–15, one per GPU. Label the node first:
#   kubectl label node <node-1> tpsp.io/node=1
#
# replicas: 0 ON PURPOSE. Actors on a node without the learner must send their chunks through
# TrajectoryRelay (a gRPC client stream of the same chunk bytes), which is not built yet: today
# an actor only publishes over iceoryx2, so these would wait for a subscriber in their own pod
# and fail after 30 s, over and over. Scale to 1 once the relay exists (and the actor has a flag
# to use it). The cluster_16gpu preset's batch of 204,800 steps assumes 16 actors; with only
# node 0's 8 the learner simply waits for twice as many chunks per update.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: tpsp-node1
  namespace: tpsp
  labels: {app.kubernetes.io/name: tpsp-node1, app.kubernetes.io/part-of: tpsp}
spec:
  replicas: 0
  # Never two pods of one node at once: they would share neither memory nor actor ids.
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: tpsp-node1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: tpsp-node1, app.kubernetes.io/part-of: tpsp}
    spec:
      nodeSelector: {tpsp.io/node: "1"}
      terminationGracePeriodSeconds: 60
      containers:
        - name: actor-8
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-8, --id, "8"]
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
        - name: actor-9
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-9, --id, "9"]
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
        - name: actor-10
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-10, --id, "10"]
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
        - name: actor-11
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-11, --id, "11"]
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
        - name: actor-12
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-12, --id, "12"]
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
        - name: actor-13
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-13, --id, "13"]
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
        - name: actor-14
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-14, --id, "14"]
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
        - name: actor-15
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-15, --id, "15"]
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
