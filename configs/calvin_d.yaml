# MDT on CALVIN D->D, the paper's setup (Tab. hyperparameters; CALVIN experiment details):
# static camera 224 px and gripper camera 84 px with random-shift augmentation (pad 10 / 4, the
# `paper` preset's defaults), CLIP-normalised; frozen CLIP goal encoders (ViT-B/16 image,
# ViT-B/32 text); action chunk 10; batch 512; 20k steps on the smaller dataset.
# Needs: the task_D_D download at data.calvin.path, local CLIP weights (set
#   --set model.encoder.clip_vision_path=... --set model.encoder.clip_text_path=...),
# 4 GPUs (Ray Train workers; --set train.num_workers=1 trains on one), and calvin_env for the
# final evaluation (README "Official CALVIN"; else --no-eval).
name: calvin_d
seed: 242                 # the authors' default (released models: 42 / 142 / 242)
policy: mdt
model_preset: paper_clip
data:
  benchmark: calvin
  calvin:
    path: data/calvin/task_D_D     # contains training/ and validation/
    split: training
    lang_folder: lang_annotations  # the raw sentences feed CLIP; any lang_* folder works
    goal_p: 0.1           # paper: geometric goal sampling, p 0.1, 20-50 frames ahead
    goal_min: 20
    goal_max: 50
    goal_offset_mode: paper
train:
  max_steps: 20000        # paper: 20k steps on the smaller dataset (D)
  batch_vis: 512          # paper: batch 512 (authors: 128 per dataset per GPU on 4 GPUs)
  batch_lang: 512
  lr: 1.0e-4
  betas: [0.9, 0.9]
  weight_decay: 0.05
  warmup_steps: 400       # authors' tri-stage schedule warms up over the first 2 %
  checkpoint_every: 2500
  log_every: 100
  precision: bf16-mixed   # authors: precision 16; bf16 needs no loss scaling on A100/H100
  # the paper's 4 GPUs with DDP: 128 + 128 windows per GPU, CLA negatives gathered over all 4
  # (model.cla.distributed_negatives); one node or several (--ray-address, README "Deployment")
  num_workers: 4
  use_gpu: true
  loader_workers: 2       # DataLoader processes of each GPU worker
eval:
  benchmark: calvin_env   # the official simulator, scene D
  sequences: official     # CALVIN's 1000 chains (get_sequences, seed 0)
  num_chains: 1000
  chain_length: 5
  max_steps_per_task: 360 # CALVIN's EP_LEN
  execute_steps: 10       # authors: all 10 predicted actions run open-loop
  num_workers: 8
  calvin_env:
    scene: calvin_scene_D
    use_egl: true         # GPU rendering; false on a CPU-only machine (~8 env steps/s)
