# Merge the shards of sweep-job.yaml once it is complete.
apiVersion: batch/v1
kind: Job
metadata:
  name: swarm-merge
spec:
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: registry.example.org/swarm:0.1.0
          workingDir: /swarm
          command: ["/bin/sh", "-c", "exec swarm sweep merge /results/shard-* --out /results/merged"]
          volumeMounts:
            - { name: results, mountPath: /results }
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: swarm-results
