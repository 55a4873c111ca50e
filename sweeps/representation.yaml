# Representation ablation (paper Table 5): the same planner on Video DiT latents, perspective
# ("BEV") features of a ResNet, or a VLM's hidden states. Each row is an overlay under
# configs/ablations/; the BEV and VLM rows need local weights (image_pretrained / vlm_pretrained)
# off the tiny preset, e.g. `-- --model.init_args.vlm_pretrained=/models/Qwen2.5-VL-3B` offline.
name: representation
project: drivelaw  # the stage configs' WandbLogger project: `wandb sweep` creates the sweep where its runs log
method: grid
metric:
  name: test/l2_uniad_3s  # L2 at 3 s (UniAD: the error at t), the convention of the paper's nuScenes table
  goal: minimize
parameters:
  config:
    values:
      - configs/ablations/representation_video.yaml
      - configs/ablations/representation_bev.yaml
      - configs/ablations/representation_vlm.yaml
command:
  - ${env}
  - drivelaw
  - fit
  - --config
  - configs/stage3.yaml
  - --test_after_fit=true
  - ${args}
