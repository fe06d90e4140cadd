# piano-serve on Ray Serve (CPU-only). Application builder: service.scale.ray_app:build.
#
#   piano-serve --ray                                   # local Ray instance, this file, http://127.0.0.1:8000
#   piano-serve --ray --ray-address auto --host 0.0.0.0 # on a node of a running cluster
#   serve run deploy/ray/serve_config.yaml              # the same with Ray's own CLI
#   serve deploy deploy/ray/serve_config.yaml -a http://HEAD:8265   # a long-running cluster (dashboard API)
#
# Every replica needs the package (pip install ".[scale]"), the PIANO model file (PIANO_MODEL), and the model
# files named by the settings; relative paths are resolved against the directory holding service/.
# The numbers below fit one laptop-sized machine; docs/scaling.md has the cluster variant and sizing.

proxy_location: EveryNode          # an HTTP proxy on every node: put the load balancer in front of all of them
http_options:
  host: 127.0.0.1                  # 0.0.0.0 on a cluster node
  port: 8000
  request_timeout_s: 900           # whole-request limit at the proxy (large MRI uploads); the app has its own
  keep_alive_timeout_s: 5

applications:
  - name: piano
    route_prefix: /
    import_path: service.scale.ray_app:build
    runtime_env:
      env_vars:
        OMP_NUM_THREADS: "1"       # one onnxruntime/numpy thread per replica: scale with replicas, not threads
    args:
      models: auto                 # the PIANO layer, plus the MRI encoder / photo models whose files exist
      settings:                    # any service setting (PIANO_SERVE_* environment variables apply too)
        store_backend: local       # s3 on more than one replica: results must be shared (docs/scaling.md)
        # s3_bucket: piano-results
        # s3_endpoint_url: http://minio.storage:9000
        # s3_lifecycle: true
        onnx_threads: 1
    deployments:
      # The FastAPI app (decoding, encoding, result store). CPU-bound per request: scale on ongoing requests.
      - name: PianoIngress
        max_ongoing_requests: 64
        ray_actor_options:
          num_cpus: 0.5
        autoscaling_config:
          min_replicas: 1
          initial_replicas: 1
          max_replicas: 4
          target_ongoing_requests: 16
          upscale_delay_s: 10
          downscale_delay_s: 120
      # The PIANO layer with Ray Serve's dynamic batching (@serve.batch; rows per model call).
      - name: model_piano_layer
        max_ongoing_requests: 64   # must exceed max_batch_size for batches to fill
        max_queued_requests: 256   # beyond this the ingress answers 503 + Retry-After
        ray_actor_options:
          num_cpus: 0.5
        user_config:
          max_batch_size: 32
          batch_wait_timeout_s: 0.002
        autoscaling_config:
          min_replicas: 1
          initial_replicas: 1
          max_replicas: 4
          target_ongoing_requests: 32
          upscale_delay_s: 10
          downscale_delay_s: 120
      # The MRI models (models/mri, committed): the encoder, the bone net that refines every scan's fit
      # (a 3D U-Net on the scan at 2 mm) and the fine bone net the labels come from (below). Serve rejects entries for deployments the
      # application lacks, so drop these where models/mri is not installed.
      - name: model_mri_encoder
        max_ongoing_requests: 16
        ray_actor_options: {num_cpus: 0.25}
        user_config: {max_batch_size: 8, batch_wait_timeout_s: 0.01}
        autoscaling_config: {min_replicas: 1, initial_replicas: 1, max_replicas: 8, target_ongoing_requests: 4}
      - name: model_mri_bonenet
        max_ongoing_requests: 8
        ray_actor_options: {num_cpus: 0.5}
        user_config: {max_batch_size: 4, batch_wait_timeout_s: 0.01}
        autoscaling_config: {min_replicas: 1, initial_replicas: 1, max_replicas: 8, target_ongoing_requests: 2}
      # The fine bone net the label volume comes from: the same U-Net at 1 mm over each part of the fitted
      # hand (six calls per scan, each grid its own size, so batching rarely joins two).
      - name: model_mri_bonenet_fine
        max_ongoing_requests: 12
        ray_actor_options: {num_cpus: 0.5}
        user_config: {max_batch_size: 1, batch_wait_timeout_s: 0.0}
        autoscaling_config: {min_replicas: 1, initial_replicas: 1, max_replicas: 8, target_ongoing_requests: 3}
      # The finger pose net the bone fit starts from: one batch of five small crops per scan.
      - name: model_mri_finger_pose
        max_ongoing_requests: 16
        ray_actor_options: {num_cpus: 0.25}
        user_config: {max_batch_size: 4, batch_wait_timeout_s: 0.01}
        autoscaling_config: {min_replicas: 1, initial_replicas: 1, max_replicas: 4, target_ongoing_requests: 4}
