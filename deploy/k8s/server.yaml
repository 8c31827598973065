# The API server: stateless (the database and the object store hold everything), behind a
# Service; no in-process workers (`--workers 0`), those are worker.yaml's.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: flyscan-server
  namespace: flyscan
  labels:
    app.kubernetes.io/name: flyscan
    app.kubernetes.io/component: server
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: flyscan
      app.kubernetes.io/component: server
  template:
    metadata:
      labels:
        app.kubernetes.io/name: flyscan
        app.kubernetes.io/component: server
    spec:
      # Longer than FLYSCAN_SHUTDOWN_GRACE_S: requests in flight finish, streams end.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: server
          image: flyscan:latest
          args: ["serve", "--workers", "0", "--listen", "0.0.0.0:8080", "--data", "/var/lib/flyscan"]
          ports:
            - name: http
              containerPort: 8080
          envFrom:
            - configMapRef:
                name: flyscan-config
            - secretRef:
                name: flyscan-secrets
          env:
            - name: FLYSCAN_SHUTDOWN_GRACE_S
              value: "10"
          # Ready when the database and the object store answer; alive while it serves.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 6
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 60
          resources:
            requests:
              cpu: 250m
              memory: 256Mi
            limits:
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            # Archive spool and the free-space checks of uploads.
            - name: data
              mountPath: /var/lib/flyscan
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          emptyDir:
            sizeLimit: 20Gi
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
---
apiVersion: v1
kind: Service
metadata:
  name: flyscan
  namespace: flyscan
  labels:
    app.kubernetes.io/name: flyscan
    app.kubernetes.io/component: server
spec:
  selector:
    app.kubernetes.io/name: flyscan
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 80
      targetPort: http
