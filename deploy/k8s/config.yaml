# Settings of every flyscan process (read from the environment; deploy/README.md lists them
# all). Secrets are in secret.yaml.
apiVersion: v1
kind: ConfigMap
metadata:
  name: flyscan-config
  namespace: flyscan
  labels:
    app.kubernetes.io/name: flyscan
data:
  FLYSCAN_STORE_URL: s3://flyscan/objects
  AWS_REGION: us-east-1
  # For S3-compatible storage other than AWS (MinIO, Ceph, ...); remove for AWS itself.
  AWS_ENDPOINT: http://minio.flyscan.svc:9000
  FLYSCAN_MAX_UPLOAD_BYTES: "68719476736"
  FLYSCAN_PROJECT_QUOTA_BYTES: "0"
  FLYSCAN_UPLOAD_EXPIRY_HOURS: "24"
  FLYSCAN_CORS_ORIGINS: "*"
  RUST_LOG: info
