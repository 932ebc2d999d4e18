# Node 1 of 2 (ARCHITECTURE §11): actors 8–15, one per GPU. Label the node first:
#   kubectl label node <node-1> tpsp.io/node=1
#
# These actors share no memory with the learner (it runs on node 0): each streams its chunks to
# the learner's trajectory relay (tpsp.v1.TrajectoryRelay; Service tpsp-learner-relay in
# 40-node0.yaml), whose address the coordinator hands it in its heartbeats
# (`actor run --transport grpc`). The cluster_16gpu preset's batch of 204,800 steps assumes 16
# actors; without this Job, the learner waits for twice as many chunks from node 0 per update.
# One pod (a Job's parallelism is 1 unless set): two would share actor ids.
apiVersion: batch/v1
kind: Job
metadata:
  name: tpsp-node1
  namespace: tpsp
  labels: {app.kubernetes.io/name: tpsp-node1, app.kubernetes.io/part-of: tpsp}
spec:
  # A finite run: the Job completes when every container of its pod has exited 0 (they do
  # when the coordinator says `stop` at run.env_steps); a container that fails is restarted in
  # place (restartPolicy OnFailure), so the pod and its shared memory survive it.
  backoffLimit: 100
  template:
    metadata:
      labels: {app.kubernetes.io/name: tpsp-node1, app.kubernetes.io/part-of: tpsp}
    spec:
      restartPolicy: OnFailure
      nodeSelector: {tpsp.io/node: "1"}
      terminationGracePeriodSeconds: 60
      containers:
        - name: actor-8
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-8, --id, "8", --transport, grpc]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
        - name: actor-9
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-9, --id, "9", --transport, grpc]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
        - name: actor-10
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-10, --id, "10", --transport, grpc]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
        - name: actor-11
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-11, --id, "11", --transport, grpc]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
        - name: actor-12
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-12, --id, "12", --transport, grpc]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
        - name: actor-13
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-13, --id, "13", --transport, grpc]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
        - name: actor-14
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-14, --id, "14", --transport, grpc]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
        - name: actor-15
          image: tpsp:local
          imagePullPolicy: Never
          command: [actor, run, --coordinator, "http://tpsp-coordinator:50061", --name, actor-15, --id, "15", --transport, grpc]
          env:
            - {name: RUST_LOG, value: info}
            - name: TPSP_TOKEN
              valueFrom: {secretKeyRef: {name: tpsp-token, key: token, optional: true}}
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {nvidia.com/gpu: 1}
