# overlays: stage3
# nuScenes open-loop planning (the paper's "Planning performance on NuScenes" table; ST-P3 / UniAD
# protocol): L2 and collision at 1 / 2 / 3 s over every keyframe of the val scenes, not one
# example per scene:
#   drivelaw data convert nuscenes --root /data/nuscenes --version v1.0-trainval --out data/shards/
#   drivelaw test --config configs/stage3.yaml --config configs/nuscenes_eval.yaml --ckpt_path stage3.ckpt
# A nuScenes scene is one clip; every anchor with 1.5 s of history and 3 s of future on the 2 Hz
# keyframe grid (from the scene's first keyframe) is one example, keyed <clip>-a<frame>. The
# ground truth is 6 poses at 0.5 s (3 s); a planner trained on 8 (4 s) is scored on its first 6,
# with the 4 s motion prompt it was trained with. Collision counts vehicle and human boxes only
# (agent_categories), as ST-P3 / UniAD / VAD's rasterised check does; PlanningMetricsReport's
# defaults already follow their footprint (anchor heading) and skip steps where the GT box
# collides. Compare with the paper on the UniAD rows
# (test/l2_uniad_*, test/collision_uniad_*). On several ranks every anchor is scored once too
# (each rank reads its own scenes once; drivelaw.data.pipeline).
data:
  init_args:
    future_poses: 6
    future_rate_hz: 2.0
    eval_anchors: all
    anchor_rate_hz: 2.0
    prompt_future_s: 4.0
    agent_categories: [vehicle., human.]  # no barriers, cones, debris, bicycle racks, animals
    with_future_frames: false  # nothing trains at test time: no future frames to decode
    test_shards:
      - data/shards/val-nuscenes-*.tar
