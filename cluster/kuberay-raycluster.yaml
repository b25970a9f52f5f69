# A KubeRay RayCluster for hiqc sweeps: a CPU head (the sweep driver, no trials) and a group of GPU
# workers, one GPU each, in Ray's image with Python 3.11 and CUDA.
#
#   kubectl apply -f cluster/kuberay-raycluster.yaml
#   kubectl port-forward svc/hiqc-head-svc 8265:8265   then `hiqc sweep submit SPEC --address http://127.0.0.1:8265`
#
# Every pod installs this project with its gpu extra (JAX's CUDA 12 wheels, CUDA and cuDNN from pip, for
# an NVIDIA driver 525 or newer on the nodes; for JAX's CUDA 13 wheels, a driver 580 or newer, write
# [gpu-cuda13] instead of [gpu] in the install command), from the checkout on the volume `hiqc-source`
# (a ReadOnlyMany claim holding the project, e.g. filled with `kubectl cp`), into a virtual
# environment on the pod that sees Ray's own packages. The sweep's `storage` is an s3://BUCKET/PREFIX
# (credentials from the pods' service account or AWS_* variables from a Secret), and its tracking
# server an MLflow server (`hiqc tracking serve` on PostgreSQL) whose URL the pods reach. Ray's token
# comes from the Secret `hiqc-ray-token` (key `auth_token`).
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: hiqc
spec:
  rayVersion: "2.61.0"
  enableInTreeAutoscaling: true
  headGroupSpec:
    rayStartParams:
      dashboard-host: "0.0.0.0"
      num-cpus: "0"
    template:
      spec:
        initContainers:
          - &install
            name: install-hiqc
            image: rayproject/ray:2.61.0-py311-gpu
            command: ["/bin/bash", "-c"]
            args:
              - python -m venv --system-site-packages /opt/hiqc/venv && /opt/hiqc/venv/bin/pip install -q -e "/opt/hiqc/src[gpu]"
            volumeMounts:
              - {name: hiqc-source, mountPath: /opt/hiqc/src, readOnly: true}
              - {name: hiqc-venv, mountPath: /opt/hiqc/venv}
        containers:
          - name: ray-head
            image: rayproject/ray:2.61.0-py311-gpu
            env: &env
              - {name: PATH, value: "/opt/hiqc/venv/bin:/home/ray/anaconda3/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"}
              - {name: RAY_AUTH_MODE, value: token}
              - name: RAY_AUTH_TOKEN
                valueFrom: {secretKeyRef: {name: hiqc-ray-token, key: auth_token}}
            ports:
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            resources:
              limits: {cpu: "8", memory: 32Gi}
              requests: {cpu: "8", memory: 32Gi}
            volumeMounts: &mounts
              - {name: hiqc-source, mountPath: /opt/hiqc/src, readOnly: true}
              - {name: hiqc-venv, mountPath: /opt/hiqc/venv}
        volumes: &volumes
          - name: hiqc-source
            persistentVolumeClaim: {claimName: hiqc-source, readOnly: true}
          - name: hiqc-venv
            emptyDir: {}
  workerGroupSpecs:
    - groupName: gpu
      replicas: 2
      minReplicas: 0
      maxReplicas: 8
      rayStartParams: {}
      template:
        spec:
          initContainers:
            - *install
          containers:
            - name: ray-worker
              image: rayproject/ray:2.61.0-py311-gpu
              env: *env
              resources:
                limits: {cpu: "12", memory: 48Gi, nvidia.com/gpu: 1}
                requests: {cpu: "12", memory: 48Gi, nvidia.com/gpu: 1}
              volumeMounts: *mounts
          volumes: *volumes
