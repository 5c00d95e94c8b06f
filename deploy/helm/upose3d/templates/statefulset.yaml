{{- $name := include "upose3d.fullname" . -}}
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: {{ $name }}
  labels:
    {{- include "upose3d.labels" . | nindent 4 }}
spec:
  {{- if not .Values.autoscaling.enabled }}
  replicas: {{ .Values.replicas }}
  {{- end }}
  serviceName: {{ $name }}-replicas
  # Replicas hold no shared state but their sessions: start and stop them together.
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      {{- include "upose3d.selectorLabels" . | nindent 6 }}
  template:
    metadata:
      labels:
        {{- include "upose3d.selectorLabels" . | nindent 8 }}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: {{ .Values.server.httpPort | quote }}
        prometheus.io/path: /metrics
        {{- with .Values.podAnnotations }}
        {{- toYaml . | nindent 8 }}
        {{- end }}
    spec:
      terminationGracePeriodSeconds: {{ add .Values.server.shutdownGraceSeconds 5 }}
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: upose3d
          image: {{ include "upose3d.image" . | quote }}
          imagePullPolicy: {{ .Values.image.pullPolicy }}
          args: ["serve"]
          ports:
            - name: http
              containerPort: {{ .Values.server.httpPort }}
            - name: grpc
              containerPort: {{ .Values.server.grpcPort }}
          env:
            - name: UPOSE3D_REPLICA_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: UPOSE3D_HOST
              value: "0.0.0.0"
            - name: UPOSE3D_PORT
              value: {{ .Values.server.httpPort | quote }}
            - name: UPOSE3D_GRPC_PORT
              value: {{ .Values.server.grpcPort | quote }}
            - name: UPOSE3D_LOG_FORMAT
              value: {{ .Values.server.logFormat | quote }}
            - name: UPOSE3D_MAX_CONCURRENT
              value: {{ .Values.server.maxConcurrent | quote }}
            - name: UPOSE3D_REQUEST_TIMEOUT_S
              value: {{ .Values.server.requestTimeoutSeconds | quote }}
            - name: UPOSE3D_MAX_SESSIONS
              value: {{ .Values.server.maxSessions | quote }}
            - name: UPOSE3D_SESSION_IDLE_S
              value: {{ .Values.server.sessionIdleSeconds | quote }}
            - name: UPOSE3D_INTRA_THREADS
              value: {{ .Values.server.intraThreads | quote }}
            - name: UPOSE3D_POOL_SIZE
              value: {{ .Values.server.poolSize | quote }}
            - name: UPOSE3D_SHUTDOWN_GRACE_S
              value: {{ .Values.server.shutdownGraceSeconds | quote }}
            - name: UPOSE3D_DATA_DIR
              value: /var/lib/upose3d/data
            {{- include "upose3d.storeEnv" . | nindent 12 }}
            {{- if .Values.apiKeys.existingSecret }}
            - name: UPOSE3D_API_KEYS_FILE
              value: /etc/upose3d/keys/{{ .Values.apiKeys.secretKey }}
            {{- if .Values.apiKeys.protectOps }}
            - name: UPOSE3D_AUTH_ALL
              value: "true"
            {{- end }}
            {{- end }}
            {{- with .Values.server.extraEnv }}
            {{- toYaml . | nindent 12 }}
            {{- end }}
          startupProbe:
            httpGet:
              path: /health/live
              port: http
            periodSeconds: {{ .Values.probes.periodSeconds }}
            failureThreshold: {{ .Values.probes.startupFailureThreshold }}
          livenessProbe:
            httpGet:
              path: /health/live
              port: http
            periodSeconds: {{ .Values.probes.periodSeconds }}
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /health/ready
              port: http
            periodSeconds: {{ .Values.probes.periodSeconds }}
            failureThreshold: 2
          resources:
            {{- toYaml .Values.resources | nindent 12 }}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /var/lib/upose3d/data
            - name: tmp
              mountPath: /tmp
            {{- if .Values.apiKeys.existingSecret }}
            - name: api-keys
              mountPath: /etc/upose3d/keys
              readOnly: true
            {{- end }}
      volumes:
        # Rigs when no PostgreSQL store is given (one replica's own).
        - name: data
          emptyDir: {}
        - name: tmp
          emptyDir: {}
        {{- if .Values.apiKeys.existingSecret }}
        - name: api-keys
          secret:
            secretName: {{ .Values.apiKeys.existingSecret }}
            defaultMode: 0400
        {{- end }}
      {{- with .Values.nodeSelector }}
      nodeSelector:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.tolerations }}
      tolerations:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.affinity }}
      affinity:
        {{- toYaml . | nindent 8 }}
      {{- end }}
