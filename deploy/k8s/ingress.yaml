# Optional: the API from outside (ingress-nginx shown). Uploads are resumable tus PATCHes of
# any size and event streams stay open: no body limit, no request buffering, long reads.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: flyscan
  namespace: flyscan
  annotations:
    nginx.ingress.kubernetes.io/proxy-body-size: "0"
    nginx.ingress.kubernetes.io/proxy-request-buffering: "off"
    nginx.ingress.kubernetes.io/proxy-buffering: "off"
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3600"
spec:
  ingressClassName: nginx
  rules:
    - host: flyscan.example.com
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: flyscan
                port:
                  name: http
