# One pose server: docker compose -f docker/compose.yaml up --build -d   (Compose v2.24 or newer)
# Settings: `environment` below, and docker/pepnet.env when it exists for the rest (the token goes
# there, never into this file; see pepnet.env.example). docs/DEPLOY.md explains each choice.
name: pepnet

services:
  server:
    build:
      context: ..
      dockerfile: docker/server.Dockerfile
    image: pepnet-server:0.1.0
    # On loopback only unless PUBLISH_ADDRESS says otherwise (PUBLISH_ADDRESS=0.0.0.0 docker compose
    # ... up): authentication is off until PEPNET_AUTH_TOKEN is set in pepnet.env.
    ports:
      - "${PUBLISH_ADDRESS:-127.0.0.1}:8000:8000"    # REST, /metrics, /v2/health/*
      - "${PUBLISH_ADDRESS:-127.0.0.1}:50051:50051"  # gRPC (HTTP/2): pepnet.v1 and KServe v2
    environment:
      PEPNET_INTRA_OP_THREADS: "2"  # = the CPU limit below (0 would start one thread per host core)
      PEPNET_MAX_BATCH: "32"
      PEPNET_SHUTDOWN_DELAY_S: "2"  # readiness false this long before the doors close
      PEPNET_GRACE_PERIOD_S: "15"  # then in-flight requests and streams get this long
    env_file:
      - path: pepnet.env
        required: false
    healthcheck:
      test: ["CMD", "python", "/opt/pepnet/healthcheck.py"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 30s
    restart: unless-stopped
    stop_signal: SIGTERM
    # More than shutdown delay + grace period (2 + 15 s): Docker sends SIGKILL when it runs out.
    stop_grace_period: 25s
    read_only: true
    tmpfs:
      - /tmp:size=64m  # HOME and caches; as the pod's /tmp (k8s/deployment.yaml, sizeLimit 64Mi)
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    deploy:
      resources:
        limits:
          cpus: "2"
          memory: 1g
        reservations:
          cpus: "1"
          memory: 512m
