# Job runners: any number, on any node. A worker serves no HTTP (no probes): one that hangs
# or dies loses its lease, and its job is claimed again by another from its last finished
# stage. On SIGTERM a worker finishes the job in hand (hence the long grace period).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: flyscan-worker
  namespace: flyscan
  labels:
    app.kubernetes.io/name: flyscan
    app.kubernetes.io/component: worker
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: flyscan
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: flyscan
        app.kubernetes.io/component: worker
    spec:
      terminationGracePeriodSeconds: 600
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: flyscan:latest
          args: ["worker", "--concurrency", "1", "--data", "/var/lib/flyscan"]
          envFrom:
            - configMapRef:
                name: flyscan-config
            - secretRef:
                name: flyscan-secrets
          env:
            # A job's inputs and outputs are staged here (a capture, its rectified cloud).
            - name: TMPDIR
              value: /scratch
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 12Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: scratch
              mountPath: /scratch
            - name: data
              mountPath: /var/lib/flyscan
      volumes:
        - name: scratch
          emptyDir:
            sizeLimit: 50Gi
        - name: data
          emptyDir:
            sizeLimit: 1Gi
