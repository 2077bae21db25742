# A swarm sweep as a Kubernetes Indexed Job: one pod per shard.
#   kubectl apply -f deploy/kubernetes/sweep-job.yaml
#   kubectl wait --for=condition=complete job/swarm-sweep --timeout=2h
#   kubectl apply -f deploy/kubernetes/merge-job.yaml   (see README.md)
apiVersion: batch/v1
kind: Job
metadata:
  name: swarm-sweep
spec:
  completionMode: Indexed
  completions: 16          # shards; keep SWARM_SHARD_COUNT below equal to this
  parallelism: 8           # pods at a time
  backoffLimitPerIndex: 2  # a failed shard is retried; it resumes where it stopped
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: swarm
          image: registry.example.org/swarm:0.1.0   # an image with swarm on its PATH and configs/ in /swarm
          workingDir: /swarm
          env:
            # Kubernetes sets JOB_COMPLETION_INDEX; the count is not in the environment.
            - name: SWARM_SHARD_COUNT
              value: "16"
          command: ["/bin/sh", "-c"]
          args:
            - >-
              exec swarm sweep configs/case2.toml configs/case3.toml configs/case4.toml
              --seeds 0..1000 --grid comm.drop_probability=0,0.2,0.5,0.8 --jobs 2
              --out /results/shard-$(JOB_COMPLETION_INDEX)
          resources:
            requests: { cpu: "2", memory: 1Gi }
          volumeMounts:
            - { name: results, mountPath: /results }
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: swarm-results   # ReadWriteMany, shared with the merge job
