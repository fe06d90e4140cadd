# piano-serve on Kubernetes with KubeRay (operator v1.5.1 or newer for authOptions): a RayService that keeps a
# Ray cluster running the Serve application, with results in an S3-compatible bucket.
#
#   kubectl create secret generic piano-s3 \
#     --from-literal=access_key_id=... --from-literal=secret_access_key=...   # or use IRSA / workload identity
#   kubectl apply -f deploy/ray/rayservice.yaml
#   kubectl get rayservice piano-serve            # then: the Service piano-serve-serve-svc, port 8000
#
# Image: deploy/ray/Dockerfile (the runtime image plus Ray Serve and boto3). See docs/scaling.md for sizing.
apiVersion: ray.io/v1
kind: RayService
metadata:
  name: piano-serve
spec:
  serveConfigV2: |
    proxy_location: EveryNode
    http_options:
      host: 0.0.0.0
      port: 8000
      request_timeout_s: 900
      keep_alive_timeout_s: 5
    applications:
      - name: piano
        route_prefix: /
        import_path: service.scale.ray_app:build
        runtime_env:
          env_vars:
            OMP_NUM_THREADS: "1"
        args:
          models: auto
          settings:
            store_backend: s3
            s3_bucket: piano-results              # create it with versioning off, public access blocked,
            s3_prefix: piano-results/             # default encryption on (results are patient-derived)
            s3_region: eu-central-1
            # s3_endpoint_url: http://minio.storage.svc:9000   # MinIO / Ceph RGW inside the cluster
            s3_lifecycle: true                    # expiry backstop: needs s3:Get/PutLifecycleConfiguration
            store_ttl_s: 86400
            store_max_bytes: 107374182400         # 100 GiB across all replicas
            onnx_threads: 1
            mri_workers: 3                        # job slots per ingress replica and route: about its CPUs
            rgb_workers: 1
            worker_threads: 4
            # api_keys: set PIANO_SERVE_API_KEYS from a Secret in the pod env instead of here
        deployments:
          - name: PianoIngress
            max_ongoing_requests: 32
            ray_actor_options:
              num_cpus: 1
              memory: 1073741824                  # 1 GiB: decoding a volume, encoding GLB/NIfTI
            autoscaling_config:
              min_replicas: 2                     # one per worker node survives a node loss
              max_replicas: 32
              target_ongoing_requests: 4          # photo/MRI requests hold the ingress for seconds
              upscale_delay_s: 10
              downscale_delay_s: 300
          - name: model_piano_layer
            max_ongoing_requests: 64
            max_queued_requests: 512
            ray_actor_options:
              num_cpus: 0.5
            user_config:
              max_batch_size: 32
              batch_wait_timeout_s: 0.002
            autoscaling_config:
              min_replicas: 2
              max_replicas: 16
              target_ongoing_requests: 32
              upscale_delay_s: 10
              downscale_delay_s: 300
          # With the trained MRI encoder and the photo models in the image (models: auto deploys them), add:
          # - name: model_mri_encoder
          #   ray_actor_options: {num_cpus: 1}
          #   user_config: {max_batch_size: 8, batch_wait_timeout_s: 0.01}
          #   autoscaling_config: {min_replicas: 2, max_replicas: 16, target_ongoing_requests: 4}
          # - name: model_rgb_palm        (and model_rgb_landmarks, model_rgb_lift)
          #   ray_actor_options: {num_cpus: 0.25}
          #   autoscaling_config: {min_replicas: 2, max_replicas: 8, target_ongoing_requests: 16}
  rayClusterConfig:
    rayVersion: "2.61.0"
    enableInTreeAutoscaling: true                 # Serve autoscaling asks for replicas, Ray for worker pods
    authOptions:
      mode: token                                 # KubeRay makes the token Secret and sets RAY_AUTH_TOKEN
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"                             # no replicas on the head: losing a worker never takes the GCS
        dashboard-host: 0.0.0.0
      template:
        spec:
          containers:
            - name: ray-head
              image: piano-serve-ray:latest
              resources:
                requests: {cpu: "2", memory: 4Gi}
                limits: {cpu: "2", memory: 4Gi}
              ports:
                - {containerPort: 6379, name: gcs-server}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 8000, name: serve}
    workerGroupSpecs:
      - groupName: cpu
        replicas: 2
        minReplicas: 2
        maxReplicas: 16
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: piano-serve-ray:latest
                env:
                  - name: PIANO_SERVE_S3_ACCESS_KEY_ID
                    valueFrom: {secretKeyRef: {name: piano-s3, key: access_key_id}}
                  - name: PIANO_SERVE_S3_SECRET_ACCESS_KEY
                    valueFrom: {secretKeyRef: {name: piano-s3, key: secret_access_key}}
                resources:
                  requests: {cpu: "4", memory: 8Gi}
                  limits: {cpu: "4", memory: 8Gi}
                volumeMounts:
                  - {name: scratch, mountPath: /var/lib/piano}   # upload spooling (PIANO_SERVE_TMP_DIR)
            volumes:
              - name: scratch
                emptyDir: {sizeLimit: 20Gi}
