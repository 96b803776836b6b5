# The LIBERO pretraining study (libero_pretrain.yaml) at smoke scale, runnable on a 2-core CPU
# in minutes: the same stages (pretrain -> finetune vs scratch -> compare -> report), the smoke
# MDT, 64 px scripted demos, 60 training steps, 1 rollout of 60 steps per task. It checks the
# plumbing (action-free stage 1, stage 1's checkpoint initialising stage 2, skipping, resume
# after a kill), not the paper's effect: with 60 steps and 60-step rollouts both arms scored
# success 0 (1 rollout each, 2026-12-14) and the comparison means nothing.
#
# Data (scripted expert, platform/envs/libero_expert/; it solves in/on goals only, so the
# tasks are pick-and-place ones it was checked to solve):
#   stage 1, LIBERO-90 tasks 9 (KITCHEN_SCENE1 black bowl on the plate) and 50 (LIVING_ROOM_SCENE2
#     alphabet soup in the basket), 2 demos each:
#     python -m platform.envs.libero_expert --suite libero_90 --tasks 9 50 --episodes 2 \
#       --image-size 64 --fast-render --out data/libero/smoke
#   stages 2/3, LIBERO-Long (libero_10) task 0 (alphabet soup and tomato sauce in the basket,
#     two pick-and-places), 5 demos (the study's smaller setting; ~1 min per demo here):
#     python -m platform.envs.libero_expert --suite libero_10 --tasks 0 --episodes 5 \
#       --image-size 64 --fast-render --out data/libero/smoke
#   Failed scripted episodes are not written (write_task_file keeps successes only).
# lang_fraction 0.1 rounds up to 1 labelled demo per task (platform/data/libero.py): 1 of 2 in
# stage 1, 1 of 5 in stages 2/3. Stage fingerprints cover configs and the commit, not the demo
# files: after regenerating data, rerun with --force <stage>.
name: libero_pretrain_smoke
description: LIBERO pretraining study at smoke scale (CPU, tiny scripted data)
fingerprint: [config, code]
seeds: [0]
stages:
  - name: pretrain
    kind: train
    label: PrT (action-free MGF + CLA on 2 LIBERO-90 tasks)
    config: configs/libero_smoke_90.yaml
    evaluate: false                            # no actions learned yet: nothing to roll out
    set:
      data.libero.action_free: true
      data.libero.lang_fraction: 0.1
  - name: finetune
    kind: train
    label: PrT -> LIBERO-Long task 0, 5 demos
    config: configs/libero_smoke_long.yaml
    inputs: {train.init_from: pretrain.checkpoint}   # stage 1's checkpoint initialises stage 2
    set:
      data.libero.num_demos: 5
  - name: scratch
    kind: train
    label: LfS, LIBERO-Long task 0, 5 demos
    config: configs/libero_smoke_long.yaml
    set:
      data.libero.num_demos: 5
  - name: compare
    kind: compare
    inputs: {runs: [finetune.metrics, scratch.metrics]}
    metrics: {eval/success_rate: max}
    min_band: 0.05
  - name: report
    kind: report
    title: LIBERO pretraining (MGF + CLA) vs from scratch, smoke scale
    metrics: [eval/success_rate]
    inputs: {runs: [finetune.metrics, scratch.metrics], compare: compare.result}
