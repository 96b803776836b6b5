# The paper's directional claims that the reproduction scorecard tests (a `scorecard` stage of
# a pipeline, platform/pipeline/scorecard.py). Each claim names the metric, the direction the
# paper reports for "treatment minus control", and the two rows of platform/paper_results.yaml
# the paper's own difference comes from. Which of our stages is the treatment and which the
# control is the pipeline file's business (pipelines/reproduce_smoke.yaml).
claims:
  aux_losses:
    claim: MGF + CLA together raise the average chain length (MDT with goal ResNets, ABCD->D)
    metric: eval/avg_len
    direction: higher
    paper:
      treatment: {table: "tab: MDTV ssl abalations", where: {method: MDT+Goal ResNets, cla: true, mgf: true}}
      control: {table: "tab: MDTV ssl abalations", where: {method: MDT+Goal ResNets, cla: false, mgf: false}}
  mgf_alone:
    claim: MGF alone raises the average chain length (the paper measures it with MDT-V, ABCD->D)
    metric: eval/avg_len
    direction: higher
    paper:
      treatment: {table: "tab: MDTV ssl abalations", where: {method: MDT-V, cla: false, mgf: true}}
      control: {table: "tab: MDTV ssl abalations", where: {method: MDT-V, cla: false, mgf: false}}
  cla_alone:
    claim: CLA alone raises the average chain length (the paper measures it with MDT-V, ABCD->D)
    metric: eval/avg_len
    direction: higher
    paper:
      treatment: {table: "tab: MDTV ssl abalations", where: {method: MDT-V, cla: true, mgf: false}}
      control: {table: "tab: MDTV ssl abalations", where: {method: MDT-V, cla: false, mgf: false}}
  adaln_vs_noise_token:
    claim: conditioning the decoder on the noise level through adaLN beats a noise token (Abl. 1)
    metric: eval/avg_len
    direction: higher
    paper:
      treatment: {table: "tab: MDTV ssl abalations", where: {method: MDT-V, cla: false, mgf: false}}
      control: {table: "tab: MDTV ssl abalations", where: {method: MDT-V Abl. 1, cla: false, mgf: false}}
  encoder_decoder_vs_encoder_free:
    claim: the encoder-decoder transformer beats the encoder-free one (Abl. 2)
    metric: eval/avg_len
    direction: higher
    paper:
      treatment: {table: "tab: MDTV ssl abalations", where: {method: MDT-V, cla: false, mgf: false}}
      control: {table: "tab: MDTV ssl abalations", where: {method: MDT-V Abl. 2, cla: false, mgf: false}}
  mdt_vs_mt_act:
    claim: MDT beats the MT-ACT baseline (CALVIN ABCD->D)
    metric: eval/avg_len
    direction: higher
    paper:
      treatment: {table: "tab: CALVIN Long horizon", where: {train: ABCD, method: MDT}}
      control: {table: "tab: CALVIN Long horizon", where: {train: ABCD, method: MT-ACT}}
