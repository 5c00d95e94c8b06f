apiVersion: v2
name: upose3d
description: Multi-view 3D human pose estimation with uncertainty (UPose3D) - the upose3d inference server, its replicas on one PostgreSQL rig store, and a Job that processes a recorded take.
type: application
version: 0.1.0
appVersion: "0.1.0"
keywords: [motion-capture, pose-estimation, 3d, onnx]
