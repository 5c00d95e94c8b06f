"""upose3d model toolkit (training side).

Modules:
    paths       repository-relative locations (shared data, cache, fixtures)
    camera      DESIGN.md camera model: projection, undistortion, fundamental matrix, JSON
    bvh         BVH parsing, forward kinematics, unit detection, FK cache
    skeleton    canonical joint names, per-rig joint maps, virtual markers, mirror map
    mocap       mocap source registry, canonical world, train/validation split
    synth       synthetic rigs, projection and 2D corruption -> training samples
    pointcloud  the compiler's cross-view point clouds (docs/pointcloud.md)
    golden      golden point-cloud cases for the Rust tests
    compiler    the pose compiler network, its RealNVP flow and the RLE loss
    train       compiler training on synthetic batches (python -m upose3d_train.train)
    evaluate    weighted DLT and error summaries for the training log
    export      compiler ONNX export, flow file and golden files (python -m upose3d_train.export)
    estimator2d HRNet / CPN + RLE 2D estimators and their ONNX export (never shipped untrained)
    train2d     training skeleton of the 2D estimator on COCO-format keypoints
"""

__version__ = "0.1.0"
