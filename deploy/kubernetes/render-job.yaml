# Renders one simgap training set as a Kubernetes Indexed Job: pod k renders shard k of
# `completions` (`--shard auto` reads JOB_COMPLETION_INDEX and JOB_COMPLETIONS) into
# /data/<run>/shard-KKKK-of-NNNN on a shared volume, resuming whatever a killed pod left.
# When every pod has succeeded, join the shards:
#   simgap merge /data/corridor-v1/shard-* --out /data/corridor-v1-merged
# Frame i depends only on (seed, i): any shard count gives the same dataset.
# The image: `sudo deploy/image/build.sh` writes target/image/simgap-<version>.oci.tar
# (Debian 12, lavapipe, simgap, the shipped scenes in /opt/simgap); push it to your
# registry and name it below:
#   skopeo copy oci-archive:target/image/simgap-0.1.0.oci.tar docker://registry.example.com/simgap:0.1.0
apiVersion: batch/v1
kind: Job
metadata:
  name: simgap-render-corridor-v1
spec:
  completionMode: Indexed
  completions: 8            # shards
  parallelism: 8            # pods at once
  backoffLimitPerIndex: 3   # a failed shard is retried (and resumes) on its own
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: render
          image: registry.example.com/simgap:0.1.0   # deploy/image/build.sh's image, pushed (above)
          command: ["simgap", "render", "/scenes/office_corridor.toml",
                    "--poses", "places", "--per-class", "360", "--size", "512x512",
                    "--seed", "1", "--shard", "auto", "--resume", "--jobs", "2",
                    "--with", "depth,masks", "--format", "webdataset",
                    "--out", "/data/corridor-v1"]
          env:
            - name: LP_NUM_THREADS    # lavapipe raster threads per device
              value: "2"
          resources:
            requests: { cpu: "4", memory: 4Gi }
            limits: { memory: 8Gi }
          volumeMounts:
            - { name: scenes, mountPath: /scenes, readOnly: true }
            - { name: data, mountPath: /data }
      volumes:
        - name: scenes
          configMap: { name: simgap-scenes }
        - name: data
          persistentVolumeClaim: { claimName: simgap-datasets }
