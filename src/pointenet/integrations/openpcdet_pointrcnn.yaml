# PointeNet plug-in (MGE + DSE) in OpenPCDet's PointRCNN: the keys to change in
# tools/cfgs/kitti_models/pointrcnn.yaml. Everything not shown here stays as it is.
#
# Before building the model, register the modules (e.g. at the top of tools/train.py and test.py):
#
#     from pointenet.integrations.openpcdet import register
#     register()   # adds PointeNetBackbone and PointRCNNWithDSE to pcdet's registries
#
# The plug-in runs on the raw points of each frame (16,384 after DATA_PROCESSOR.sample_points, the
# paper's setting and the "kitti" size), x, y, z in OpenPCDet's LiDAR frame plus the intensity.

MODEL:
    # PointRCNN + the DSE loss in get_training_loss. Plain "PointRCNN" also works, but then the
    # DSE branch gets no loss (use MODE: mge in that case).
    NAME: PointRCNNWithDSE

    BACKBONE_3D:
        NAME: PointeNetBackbone      # the wrapper ...
        BASE_NAME: PointNet2MSG      # ... around the usual backbone; the keys below are PointNet2MSG's
        SA_CONFIG:
            NPOINTS: [4096, 1024, 256, 64]
            RADIUS: [[0.1, 0.5], [0.5, 1.0], [1.0, 2.0], [2.0, 4.0]]
            NSAMPLE: [[16, 32], [16, 32], [16, 32], [16, 32]]
            MLPS: [[[16, 16, 32], [32, 32, 64]],
                   [[64, 64, 128], [64, 96, 128]],
                   [[128, 196, 256], [128, 196, 256]],
                   [[256, 256, 512], [256, 384, 512]]]
        FP_MLPS: [[128, 128], [256, 256], [512, 512], [512, 512]]

        POINTENET:
            MODE: mge_dse            # mge | mge_dse | mge_dse_nod (the rows of the paper's DSE ablation)
            SIZE: kitti              # kitti (16,384-point frames, ~1.4 M parameters) | slim (4,096 points)
            IN_CHANNELS: 4           # 4: x, y, z, intensity; 3: xyz only
            LOSS_WEIGHT: 1.0         # weight of the DSE loss added to PointRCNN's losses
            LABEL_MARGIN: 0.2        # only used when no point_cls_labels exist: margin (m) ignored around gt boxes
            # FRAMES: auto           # auto | batch | loop: how the frames of a batch go through the plug-in
            # CHECK_COORDS: True     # fail if the backbone reorders its input points
            # ARGS:                  # more PointeNetPlugin keyword arguments (lower case), e.g.
            #     dse: {max_range: 70.0}
            #     distance_weight: 1.0

    # The point features grow from 128 (FP_MLPS[0][-1]) to 128 + 128 = 256 channels with
    # SIZE kitti and MODE mge_dse / mge_dse_nod (128 + 64 = 192 with MODE mge; slim: +48, or +32 for mge).
    # POINT_HEAD adapts by itself; PointRCNNHead merges its XYZ_UP_LAYER output with the point
    # features and needs XYZ_UP_LAYER[-1] == that width (PointRCNNWithDSE checks it when built):
    ROI_HEAD:
        NAME: PointRCNNHead
        XYZ_UP_LAYER: [128, 256]     # MODE mge: [128, 192]; SIZE slim: [128, 176], mge [128, 160]

# OPTIMIZATION stays as it is: adam_onecycle trains every plug-in parameter.
