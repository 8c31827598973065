# kubectl apply -k deploy/k8s   (after editing secret.yaml and config.yaml; see ../README.md)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - namespace.yaml
  - config.yaml
  - secret.yaml
  - migrate-job.yaml
  - server.yaml
  - worker.yaml
  - pdb.yaml
  - ingress.yaml
  - hpa.yaml
images:
  - name: flyscan
    newTag: latest
