# KServe: Triton serving the model repository that `pepnet export --triton-repo` writes, over the
# Open Inference Protocol v2 (REST and gRPC), the same protocol `pepnet serve` speaks on /v2 and
# inference.GRPCInferenceService. Not part of kustomization.yaml: it needs KServe's CRDs and its
# `kserve-tritonserver` ClusterServingRuntime in the cluster (docs/DEPLOY.md, "KServe").
#
#   pepnet export --checkpoint runs/tiny/best.pt --triton-repo triton/
#   # triton/pepnet/config.pbtxt and triton/pepnet/1/model.onnx, copied to the storageUri below
#   kubectl apply -f docker/k8s/kserve/inferenceservice.yaml
#
# Clients do not sample windows here: they send `events` FP32 [B, N, 3], windows already sampled to
# N by the shared rule (pepnet/events.py, the SDKs' encoders), as to /v2/models/pepnet/infer.
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: pepnet-triton
  labels:
    app.kubernetes.io/name: pepnet
    app.kubernetes.io/component: kserve
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 4
    model:
      modelFormat:
        name: triton  # a Triton model repository (the onnxruntime backend, from config.pbtxt)
      protocolVersion: v2
      runtime: kserve-tritonserver
      # The folder holding pepnet/config.pbtxt and pepnet/1/model.onnx (a PVC here; s3://, gs:// too).
      storageUri: pvc://pepnet-models/triton
      ports:
        - name: h2c  # gRPC: the runtime's inference.GRPCInferenceService
          protocol: TCP
          containerPort: 9000
      resources:
        requests:
          cpu: "1"
          memory: 1Gi
        limits:
          cpu: "2"
          memory: 2Gi
