# A Ray cluster on AWS for hiqc sweeps: a CPU head node (the sweep driver, no trials) and GPU worker
# nodes, in Ray's image with Python 3.11 and CUDA. Every node installs this project with its gpu extra
# (JAX's CUDA 12 wheels; see setup_commands for CUDA 13).
#
#   ray up cluster/ray-cluster.yaml             (from the project's root: file_mounts copy it)
#   ray attach cluster/ray-cluster.yaml         then `hiqc sweep run SPEC` on the head
#
# Token authentication: create ~/.ray/auth_token on your machine first (e.g. `openssl rand -hex 32 >
# ~/.ray/auth_token`); file_mounts copy it to every node, and every `ray start` reads it there.
# Storage: the sweep's `storage` is an s3://BUCKET/PREFIX that the nodes' instance role may write;
# tracking: an MLflow server (`hiqc tracking serve` on PostgreSQL) whose URL the nodes reach.
cluster_name: hiqc
max_workers: 8
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

docker:
  image: rayproject/ray:2.61.0-py311-gpu
  container_name: ray_container
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536

available_node_types:
  head:
    # The driver, the Tune controller and the dashboard; trials run on the GPU workers.
    resources: {"CPU": 0}
    node_config:
      InstanceType: m6i.2xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200, VolumeType: gp3}
  gpu_worker:
    min_workers: 0
    max_workers: 8
    # g5.12xlarge: 4 A10G GPUs, 48 vCPUs; trials with resources.gpu 0.25 pack four per GPU.
    resources: {}
    node_config:
      InstanceType: g5.12xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200, VolumeType: gp3}

head_node_type: head

file_mounts:
  /home/ray/hiqc: .
  /home/ray/.ray/auth_token: ~/.ray/auth_token

rsync_exclude:
  - "**/.git"
  - "**/.venv"
  - "**/__pycache__"

# The project with JAX's CUDA 12 wheels (the gpu extra: CUDA and cuDNN from pip, for an NVIDIA driver
# 525 or newer), on every node (the head too: it runs the driver). For JAX's CUDA 13 wheels (a driver 580
# or newer) write [gpu-cuda13] instead of [gpu]; `hiqc doctor --address HEAD:6379` checks every node.
setup_commands:
  - pip install -q -e "/home/ray/hiqc[gpu]"

head_start_ray_commands:
  - ray stop
  - RAY_AUTH_MODE=token ray start --head --port=6379 --dashboard-host=0.0.0.0 --object-manager-port=8076 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - RAY_AUTH_MODE=token ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
