# Credentials. Replace every value (or create the Secret yourself:
#   kubectl -n flyscan create secret generic flyscan-secrets --from-literal=DATABASE_URL=... )
# and never commit real ones.
apiVersion: v1
kind: Secret
metadata:
  name: flyscan-secrets
  namespace: flyscan
  labels:
    app.kubernetes.io/name: flyscan
type: Opaque
stringData:
  DATABASE_URL: postgres://flyscan:change-me@postgres.flyscan.svc:5432/flyscan
  AWS_ACCESS_KEY_ID: change-me
  AWS_SECRET_ACCESS_KEY: change-me
  # The operator's bearer token: creating projects over HTTP, the queue in /metrics.
  FLYSCAN_OPERATOR_TOKEN: change-me
