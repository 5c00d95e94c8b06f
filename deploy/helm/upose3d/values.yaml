# Values a user sets for upose3d on Kubernetes (README "Run on Kubernetes").

image:
  # The image built from the repository's Dockerfile, pushed to your registry.
  repository: upose3d
  tag: ""            # default: the chart's appVersion
  pullPolicy: IfNotPresent

# Replicas of the server (a StatefulSet: each pod's name is its replica id, so a
# session's requests can reach the pod that owns it).
replicas: 2

# The rig store every replica shares: a PostgreSQL URL read from a Secret
# (key `url`, e.g. postgres://upose3d:PASSWORD@postgres:5432/upose3d). Without it
# each replica keeps its own rigs in an emptyDir, which only suits one replica.
rigStore:
  existingSecret: ""   # name of a Secret with the URL
  secretKey: url

# API keys (one per line) from a Secret; empty: no authentication.
apiKeys:
  existingSecret: ""
  secretKey: keys
  # Also protect /health/*, /metrics and /openapi.json (the probes then fail: keep false).
  protectOps: false

server:
  httpPort: 8080
  grpcPort: 50051
  logFormat: json
  maxConcurrent: 16
  requestTimeoutSeconds: 30
  maxSessions: 128
  sessionIdleSeconds: 300
  intraThreads: 1
  poolSize: 2
  # Seconds SIGTERM waits for requests in flight (kept below the pod's grace period).
  shutdownGraceSeconds: 30
  # More environment variables (name/value), e.g. RUST_LOG.
  extraEnv: []

resources:
  requests:
    cpu: "2"
    memory: 2Gi
  limits:
    memory: 4Gi

probes:
  # Loading and warming the models takes a while on a cold pod.
  startupFailureThreshold: 60
  periodSeconds: 5

service:
  type: ClusterIP
  httpPort: 8080
  grpcPort: 50051

podDisruptionBudget:
  enabled: true
  maxUnavailable: 1

# Scaling on our Prometheus gauge upose3d_requests_in_flight (per pod, served to
# the HPA by a Prometheus adapter as a Pods metric).
autoscaling:
  enabled: false
  minReplicas: 2
  maxReplicas: 8
  metricName: upose3d_requests_in_flight
  # Average requests in flight per pod above which the HPA adds pods.
  targetAverageValue: "8"

# A Job that runs `upose3d run` on a recorded take from a volume claim: one
# video or image folder per camera plus a calibration file in, results out.
takeJob:
  enabled: false
  name: take
  claimName: ""          # a PersistentVolumeClaim holding the take
  input: takes/take-01   # folder of the videos, relative to the claim
  calibration: takes/take-01/calibration.toml
  out: results/take-01
  method: upose3d
  extraArgs: []
  backoffLimit: 0
  activeDeadlineSeconds: 7200

nodeSelector: {}
tolerations: []
affinity: {}
podAnnotations: {}
