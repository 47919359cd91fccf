# The pose server pods. The HorizontalPodAutoscaler (hpa.yaml) owns the replica count.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pepnet
  labels:
    app.kubernetes.io/name: pepnet
    app.kubernetes.io/component: server
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: pepnet
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pepnet
        app.kubernetes.io/component: server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # > preStop sleep + PEPNET_SHUTDOWN_DELAY_S + PEPNET_GRACE_PERIOD_S (5 + 0 + 15 s), with room
      # for the batcher to answer what is queued; the kubelet sends SIGKILL when it runs out.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      # The replicas on different nodes, and zones where there are several, so that losing one
      # takes one pod. ScheduleAnyway: a cluster with fewer nodes than replicas still runs them all.
      # pod-template-hash: during a rollout the new pods spread among themselves.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: pepnet
          matchLabelKeys: [pod-template-hash]
        - maxSkew: 1
          topologyKey: topology.kubernetes.io/zone
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: pepnet
          matchLabelKeys: [pod-template-hash]
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the image's USER
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: server
          image: pepnet-server:0.1.0  # your registry's name for docker/server.Dockerfile
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
            - name: grpc
              containerPort: 50051
          envFrom:
            - configMapRef:
                name: pepnet-config  # kustomize appends the content's hash (kustomization.yaml)
          env:
            - name: PEPNET_AUTH_TOKEN  # kubectl create secret generic pepnet-auth --from-literal=token=...
              valueFrom:
                secretKeyRef:
                  name: pepnet-auth
                  key: token
                  optional: true  # without the Secret the server runs without authentication
          # Health stays open when a token is set (PEPNET_AUTH_OPEN_HEALTH, default true).
          # The gRPC door has the same two answers: `grpc: {port: 50051, service: pepnet.v1.PoseService}`
          # works as a readiness probe too (plaintext only).
          # Until the model is loaded and warm (ready), neither liveness nor readiness runs; a pod
          # that is not ready 2 minutes after its start (60 x 2 s) is restarted.
          startupProbe:
            httpGet:
              path: /v2/health/ready
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /v2/health/ready  # 503 while the model loads and from SIGTERM on
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /v2/health/live
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              # The endpoints controller removes a terminating pod from the Service while this
              # runs, so no new connection reaches the pod when SIGTERM starts the drain.
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
