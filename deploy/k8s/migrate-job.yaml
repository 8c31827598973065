# Applies the database migrations once and exits (`flyscan migrate`), before the servers and
# workers of a release use the database: they refuse a schema that is behind. Run it for
# every release (its name carries no version: delete the finished Job first, or let
# ttlSecondsAfterFinished remove it), e.g.
#   kubectl -n flyscan delete job flyscan-migrate --ignore-not-found && kubectl apply -k deploy/k8s
#   kubectl -n flyscan wait --for=condition=complete job/flyscan-migrate --timeout=10m
apiVersion: batch/v1
kind: Job
metadata:
  name: flyscan-migrate
  namespace: flyscan
  labels:
    app.kubernetes.io/name: flyscan
    app.kubernetes.io/component: migrate
spec:
  backoffLimit: 4
  activeDeadlineSeconds: 900
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: flyscan
        app.kubernetes.io/component: migrate
    spec:
      restartPolicy: OnFailure
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: migrate
          image: flyscan:latest
          args: ["migrate"]
          envFrom:
            - secretRef:
                name: flyscan-secrets
          resources:
            requests:
              cpu: 100m
              memory: 64Mi
            limits:
              memory: 256Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
