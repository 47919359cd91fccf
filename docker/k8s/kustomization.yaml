# kubectl apply -k docker/k8s   (create the Secret pepnet-auth first if you want a token)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
# The ConfigMap with a hash of its content in its name (pepnet-config-<hash>), which kustomize writes
# into the Deployment's envFrom: a changed setting rolls the pods.
configMapGenerator:
  - name: pepnet-config
    envs:
      - settings.env
    options:
      labels:
        app.kubernetes.io/name: pepnet
images:
  - name: pepnet-server
    newTag: 0.1.0
