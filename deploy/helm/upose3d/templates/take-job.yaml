{{- if .Values.takeJob.enabled }}
{{- if not .Values.takeJob.claimName }}
{{- fail "takeJob.claimName: name the PersistentVolumeClaim that holds the take" }}
{{- end }}
apiVersion: batch/v1
kind: Job
metadata:
  name: {{ include "upose3d.fullname" . }}-{{ .Values.takeJob.name }}
  labels:
    {{- include "upose3d.labels" . | nindent 4 }}
spec:
  backoffLimit: {{ .Values.takeJob.backoffLimit }}
  activeDeadlineSeconds: {{ .Values.takeJob.activeDeadlineSeconds }}
  template:
    metadata:
      labels:
        {{- include "upose3d.selectorLabels" . | nindent 8 }}
        app.kubernetes.io/component: take
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: take
          image: {{ include "upose3d.image" . | quote }}
          imagePullPolicy: {{ .Values.image.pullPolicy }}
          args:
            - run
            - --input
            - /take/{{ .Values.takeJob.input }}
            - --calibration
            - /take/{{ .Values.takeJob.calibration }}
            - --out
            - /take/{{ .Values.takeJob.out }}
            - --method
            - {{ .Values.takeJob.method | quote }}
            - --models
            - /opt/upose3d/models
            {{- range .Values.takeJob.extraArgs }}
            - {{ . | quote }}
            {{- end }}
          resources:
            {{- toYaml .Values.resources | nindent 12 }}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: take
              mountPath: /take
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: take
          persistentVolumeClaim:
            claimName: {{ .Values.takeJob.claimName }}
        - name: tmp
          emptyDir: {}
{{- end }}
