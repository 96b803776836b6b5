# The reproduction scorecard at smoke scale on the built-in play table: every ablation of the
# paper whose direction the paper states, 3 seeds each, 100 chains per trial, then a table of
# claim, the paper's difference, ours with its 95 % interval and a verdict (reproduced / not
# detected / contradicted; platform/pipeline/scorecard.py, claims in platform/paper_claims.yaml).
# The arms: MDT with MGF + CLA, without either, with each alone; the decoder ablations without
# the auxiliary losses (as the paper's Abl. 1 / 2 rows); MT-ACT. Each seed trains as a Ray task
# of one CPU, so two seeds train side by side on a 2-core machine. Hours on 2 cores; part of the
# nightly schedule (`python -m platform.pipeline schedule pipelines/reproduce_smoke.yaml --at 01:00`).
name: reproduce_smoke
description: the paper's directional claims, tested at smoke scale on the play table
fingerprint: [config, code]
seeds: [0, 1, 2]
set:
  eval.num_chains: 100
  train.num_threads: 1
stages:
  - name: mdt
    kind: train
    label: MDT + MGF + CLA
    config: configs/playtable_smoke.yaml
    set: {model.mgf.enabled: true, model.cla.enabled: true}
    resources: {num_cpus: 1}
  - name: mdt_noaux
    kind: train
    label: MDT without MGF and CLA
    config: configs/playtable_smoke.yaml
    set: {model.mgf.enabled: false, model.cla.enabled: false}
    resources: {num_cpus: 1}
  - name: mdt_mgf
    kind: train
    label: MDT with MGF only
    config: configs/playtable_smoke.yaml
    set: {model.mgf.enabled: true, model.cla.enabled: false}
    resources: {num_cpus: 1}
  - name: mdt_cla
    kind: train
    label: MDT with CLA only
    config: configs/playtable_smoke.yaml
    set: {model.mgf.enabled: false, model.cla.enabled: true}
    resources: {num_cpus: 1}
  - name: noise_token
    kind: train
    label: noise-token decoder (Abl. 1), no MGF / CLA
    config: configs/playtable_smoke.yaml
    set: {model.transformer.noise_conditioning: token, model.mgf.enabled: false, model.cla.enabled: false}
    resources: {num_cpus: 1}
  - name: encoder_free
    kind: train
    label: encoder-free decoder (Abl. 2), no MGF / CLA
    config: configs/playtable_smoke.yaml
    set: {model.transformer.architecture: encoder_free, model.mgf.enabled: false, model.cla.enabled: false}
    resources: {num_cpus: 1}
  - name: mt_act
    kind: train
    label: MT-ACT baseline
    config: configs/playtable_smoke.yaml
    set: {policy: mt_act, model_preset: smoke}
    resources: {num_cpus: 1}
  - name: scorecard
    kind: scorecard
    title: Reproduction scorecard (smoke scale, play table)
    inputs: {runs: [mdt.units, mdt_noaux.units, mdt_mgf.units, mdt_cla.units, noise_token.units,
                    encoder_free.units, mt_act.units]}
    claims:
      - {claim: aux_losses, treatment: mdt, control: mdt_noaux}
      - {claim: mgf_alone, treatment: mdt_mgf, control: mdt_noaux}
      - {claim: cla_alone, treatment: mdt_cla, control: mdt_noaux}
      - {claim: adaln_vs_noise_token, treatment: mdt_noaux, control: noise_token}
      - {claim: encoder_decoder_vs_encoder_free, treatment: mdt_noaux, control: encoder_free}
      - {claim: mdt_vs_mt_act, treatment: mdt, control: mt_act}
  - name: report
    kind: report
    title: Reproduction scorecard and results (smoke scale, play table)
    inputs: {runs: [mdt.metrics, mdt_noaux.metrics, mdt_mgf.metrics, mdt_cla.metrics,
                    noise_token.metrics, encoder_free.metrics, mt_act.metrics],
             scorecard: scorecard.result}
