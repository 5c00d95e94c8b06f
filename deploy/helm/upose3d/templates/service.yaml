{{- $name := include "upose3d.fullname" . -}}
# The API: every ready replica.
apiVersion: v1
kind: Service
metadata:
  name: {{ $name }}
  labels:
    {{- include "upose3d.labels" . | nindent 4 }}
spec:
  type: {{ .Values.service.type }}
  selector:
    {{- include "upose3d.selectorLabels" . | nindent 4 }}
  ports:
    - name: http
      port: {{ .Values.service.httpPort }}
      targetPort: http
    - name: grpc
      port: {{ .Values.service.grpcPort }}
      targetPort: grpc
---
# One DNS name per replica (<pod>.<this service>): where a session's requests go
# (its id starts with the pod name; another replica answers 421 naming it).
apiVersion: v1
kind: Service
metadata:
  name: {{ $name }}-replicas
  labels:
    {{- include "upose3d.labels" . | nindent 4 }}
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    {{- include "upose3d.selectorLabels" . | nindent 4 }}
  ports:
    - name: http
      port: {{ .Values.server.httpPort }}
      targetPort: http
    - name: grpc
      port: {{ .Values.server.grpcPort }}
      targetPort: grpc
