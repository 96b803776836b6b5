# The nightly reproduction at the paper's scale (configs/playtable_paper.yaml: the paper
# preset, 200 k frames, 20 k steps, 1000 chains), meant for a GPU cluster:
#   python -m platform.pipeline pipelines/nightly_paper.yaml \
#       --ray-address ray://<head>:10001 --tracking-uri http://<mlflow>:5000
# Three seeds, as the paper's tables; same comparison and report as nightly.yaml.
name: nightly_paper
description: nightly reproduction, paper scale, play table (GPU cluster)
fingerprint: [config, code]
seeds: [0, 1, 2]
set:
  train.accelerator: gpu
  # each seed trains on 4 GPUs with DDP (Ray Train), 128 + 128 windows per GPU as the paper
  train.num_workers: 4
  train.use_gpu: true
  train.batch_vis: 512
  train.batch_lang: 512
  train.precision: bf16-mixed
stages:
  - name: mdt
    kind: train
    label: MDT + MGF + CLA
    config: configs/playtable_paper.yaml
    resources: {num_cpus: 1}   # each seed's driver is a Ray task; Ray Train reserves its 4 GPU workers
    set: {model.mgf.enabled: true, model.cla.enabled: true}
    paper: {table: "tab: MDTV ssl abalations", where: {method: MDT+Goal ResNets, cla: true, mgf: true}}
  - name: mdt_noaux
    kind: train
    label: MDT without MGF and CLA
    config: configs/playtable_paper.yaml
    resources: {num_cpus: 1}   # each seed's driver is a Ray task; Ray Train reserves its 4 GPU workers
    set: {model.mgf.enabled: false, model.cla.enabled: false}
    paper: {table: "tab: MDTV ssl abalations", where: {method: MDT+Goal ResNets, cla: false, mgf: false}}
  - name: mt_act
    kind: train
    label: MT-ACT baseline
    config: configs/playtable_paper.yaml
    resources: {num_cpus: 1}   # each seed's driver is a Ray task; Ray Train reserves its 4 GPU workers
    set: {policy: mt_act, model_preset: paper}
    paper: {table: "tab: CALVIN Long horizon", where: {train: ABCD, method: MT-ACT}}
  - name: compare
    kind: compare
    inputs: {runs: [mdt.metrics, mdt_noaux.metrics, mt_act.metrics]}
    metrics: {eval/avg_len: max, eval/sr_1: max, eval/sr_5: max}
    history: 7
    k: 2.0
    min_band: 0.05      # 1000 chains: the paper's seed stds are 0.02-0.18
    effects:
      - {better: mdt, worse: mdt_noaux, metric: eval/avg_len}
      - {better: mdt, worse: mt_act, metric: eval/avg_len}
  - name: report
    kind: report
    title: Nightly MDT reproduction (paper scale, play table)
    inputs: {runs: [mdt.metrics, mdt_noaux.metrics, mt_act.metrics], compare: compare.result}
