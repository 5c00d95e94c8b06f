{{/* The release's resource names and labels. */}}
{{- define "upose3d.fullname" -}}
{{- if contains .Chart.Name .Release.Name -}}
{{- .Release.Name | trunc 50 | trimSuffix "-" -}}
{{- else -}}
{{- printf "%s-%s" .Release.Name .Chart.Name | trunc 50 | trimSuffix "-" -}}
{{- end -}}
{{- end -}}

{{- define "upose3d.selectorLabels" -}}
app.kubernetes.io/name: {{ .Chart.Name }}
app.kubernetes.io/instance: {{ .Release.Name }}
{{- end -}}

{{- define "upose3d.labels" -}}
{{ include "upose3d.selectorLabels" . }}
app.kubernetes.io/version: {{ .Chart.AppVersion | quote }}
app.kubernetes.io/managed-by: {{ .Release.Service }}
helm.sh/chart: {{ printf "%s-%s" .Chart.Name .Chart.Version }}
{{- end -}}

{{- define "upose3d.image" -}}
{{- printf "%s:%s" .Values.image.repository (default .Chart.AppVersion .Values.image.tag) -}}
{{- end -}}

{{/* The environment every upose3d container gets: the rig store and the keys. */}}
{{- define "upose3d.storeEnv" -}}
{{- if .Values.rigStore.existingSecret }}
- name: UPOSE3D_RIG_STORE
  valueFrom:
    secretKeyRef:
      name: {{ .Values.rigStore.existingSecret }}
      key: {{ .Values.rigStore.secretKey }}
{{- end }}
{{- end -}}
