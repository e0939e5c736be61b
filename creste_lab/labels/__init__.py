"""Label generation (reference §2): depth completion, DINOv2 targets, instances, elevation in the BEV.

Modules:

- :mod:`~creste_lab.labels.depth`: sparse LiDAR depth and dense completion (bilateral or the reference's IDW).
- :mod:`~creste_lab.labels.teacher`: the DINOv2 teacher adapter (re-exports the three below);
  :mod:`~creste_lab.labels.dinov2`: the ViT; :mod:`~creste_lab.labels.teacher_weights`: its offline weights (cached
  and hash-checked); :mod:`~creste_lab.labels.pca`: the PCA targets.
- :mod:`~creste_lab.labels.dbscan`: DBSCAN, multi-threshold DBSCAN, RANSAC ground plane.
- :mod:`~creste_lab.labels.instances`: the instance-source protocol, static segments, dynamic instances, IoU merge.
- :mod:`~creste_lab.labels.bev`: static/dynamic/elevation BEV maps.
- :mod:`~creste_lab.labels.pipeline`: per-keyframe products and :class:`LabelConfig`.
- :mod:`~creste_lab.labels.writer`: the resumable, sharded label-set writer; :mod:`~creste_lab.labels.commands`: the CLI function.
- :mod:`~creste_lab.labels.evaluate`: agreement with the embedded world's ground truth and with the real ZOD masks.

Every departure from the paper and the reference code is listed in ``docs/labels.md``.
"""
