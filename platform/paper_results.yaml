# The paper's result tables as data (Reuss et al., RSS 2024: the tables of the paper's LaTeX source).
# Each table is keyed by the \label of its LaTeX table; `columns` says what each number is.
# Success rates are fractions (the .tex prints CALVIN rates as percent in one table and as
# fractions in another; both are stored as fractions here). LIBERO rates stay in percent, as
# printed. `*_std` is the +- the paper prints (std over 3 seeds). The compare and report stages
# read this file (platform/pipeline/compare.py); no paper number is typed into code.
# Printed as in the .tex although inconsistent there (avg_len != sum of the success rates):
# "tab: CALVIN Long horizon" ABCD Distill-D (3.12 vs 3.16), "tab: MDTV ssl abalations"
# MDT-V Abl. 1 (3.45 vs 3.58) and MDT-V with CLA only (4.37 vs 4.32).
source: Reuss et al., Multimodal Diffusion Transformer, RSS 2024 (LaTeX tables)
tables:
  "tab: CALVIN Long horizon":
    caption: CALVIN D->D and ABCD->D, 1000 chains, mean over 3 seeds
    keys: [train, method]
    columns: {sr_1: fraction, sr_2: fraction, sr_3: fraction, sr_4: fraction, sr_5: fraction,
              avg_len: instructions, avg_len_std: instructions}
    rows:
      - {train: D, method: HULC, sr_1: 0.825, sr_2: 0.668, sr_3: 0.520, sr_4: 0.393, sr_5: 0.275, avg_len: 2.68, avg_len_std: 0.11}
      - {train: D, method: LAD, sr_1: 0.887, sr_2: 0.699, sr_3: 0.545, sr_4: 0.427, sr_5: 0.322, avg_len: 2.88, avg_len_std: 0.19}
      - {train: D, method: Distill-D, sr_1: 0.867, sr_2: 0.715, sr_3: 0.570, sr_4: 0.459, sr_5: 0.356, avg_len: 2.97, avg_len_std: 0.04}
      - {train: D, method: MT-ACT, sr_1: 0.884, sr_2: 0.722, sr_3: 0.572, sr_4: 0.449, sr_5: 0.353, avg_len: 2.98, avg_len_std: 0.05}
      - {train: D, method: MDT, sr_1: 0.933, sr_2: 0.824, sr_3: 0.715, sr_4: 0.609, sr_5: 0.511, avg_len: 3.59, avg_len_std: 0.07}
      - {train: D, method: MDT-V, sr_1: 0.937, sr_2: 0.845, sr_3: 0.741, sr_4: 0.644, sr_5: 0.556, avg_len: 3.72, avg_len_std: 0.05}
      - {train: ABCD, method: HULC, sr_1: 0.889, sr_2: 0.733, sr_3: 0.587, sr_4: 0.475, sr_5: 0.383, avg_len: 3.06, avg_len_std: 0.07}
      - {train: ABCD, method: Distill-D, sr_1: 0.863, sr_2: 0.727, sr_3: 0.601, sr_4: 0.512, sr_5: 0.417, avg_len: 3.16, avg_len_std: 0.06}
      - {train: ABCD, method: MT-ACT, sr_1: 0.871, sr_2: 0.698, sr_3: 0.534, sr_4: 0.400, sr_5: 0.293, avg_len: 2.80, avg_len_std: 0.03}
      - {train: ABCD, method: RoboFlamingo, sr_1: 0.964, sr_2: 0.896, sr_3: 0.824, sr_4: 0.740, sr_5: 0.660, avg_len: 4.09, avg_len_std: 0.00}
      - {train: ABCD, method: MDT, sr_1: 0.978, sr_2: 0.938, sr_3: 0.888, sr_4: 0.831, sr_5: 0.770, avg_len: 4.41, avg_len_std: 0.03}
      - {train: ABCD, method: MDT-V, sr_1: 0.986, sr_2: 0.958, sr_3: 0.916, sr_4: 0.862, sr_5: 0.801, avg_len: 4.52, avg_len_std: 0.02}

  "tab: MDTV ssl abalations":
    caption: MGF and CLA on/off, CALVIN ABCD->D, 1000 chains, 3 seeds (Abl. 1/2 are the decoder ablations)
    keys: [method, cla, mgf]
    columns: {sr_1: fraction, sr_2: fraction, sr_3: fraction, sr_4: fraction, sr_5: fraction,
              avg_len: instructions, avg_len_std: instructions}
    rows:
      - {method: MDT-V Abl. 1, cla: false, mgf: false, sr_1: 0.914, sr_2: 0.782, sr_3: 0.675, sr_4: 0.588, sr_5: 0.487, avg_len: 3.58, avg_len_std: 0.18}
      - {method: MDT-V Abl. 2, cla: false, mgf: false, sr_1: 0.693, sr_2: 0.405, sr_3: 0.190, sr_4: 0.092, sr_5: 0.031, avg_len: 1.41, avg_len_std: 0.04}
      - {method: MDT-V, cla: false, mgf: false, sr_1: 0.971, sr_2: 0.907, sr_3: 0.840, sr_4: 0.766, sr_5: 0.698, avg_len: 4.18, avg_len_std: 0.10}
      - {method: MDT-V, cla: true, mgf: false, sr_1: 0.977, sr_2: 0.927, sr_3: 0.868, sr_4: 0.808, sr_5: 0.786, avg_len: 4.32, avg_len_std: 0.06}
      - {method: MDT-V, cla: false, mgf: true, sr_1: 0.986, sr_2: 0.946, sr_3: 0.903, sr_4: 0.851, sr_5: 0.794, avg_len: 4.48, avg_len_std: 0.03}
      - {method: MDT-V, cla: true, mgf: true, sr_1: 0.989, sr_2: 0.958, sr_3: 0.916, sr_4: 0.862, sr_5: 0.801, avg_len: 4.52, avg_len_std: 0.02}
      - {method: MDT, cla: false, mgf: false, sr_1: 0.882, sr_2: 0.753, sr_3: 0.653, sr_4: 0.557, sr_5: 0.481, avg_len: 3.34, avg_len_std: 0.06}
      - {method: MDT+Goal ResNets, cla: false, mgf: false, sr_1: 0.886, sr_2: 0.764, sr_3: 0.651, sr_4: 0.565, sr_5: 0.48, avg_len: 3.34, avg_len_std: 0.05}
      - {method: MDT, cla: true, mgf: true, sr_1: 0.978, sr_2: 0.938, sr_3: 0.888, sr_4: 0.831, sr_5: 0.77, avg_len: 4.41, avg_len_std: 0.03}
      - {method: MDT+Goal ResNets, cla: true, mgf: true, sr_1: 0.978, sr_2: 0.923, sr_3: 0.862, sr_4: 0.807, sr_5: 0.735, avg_len: 4.31, avg_len_std: 0.08}

  "tab: libero ablations":
    caption: LIBERO suites, success rate in percent, 20 rollouts per task, 3 seeds
    keys: [method, lang, cla, mgf]
    columns: {spatial: percent, spatial_std: percent, object: percent, object_std: percent,
              goal: percent, goal_std: percent, long: percent, long_std: percent,
              libero_90: percent, libero_90_std: percent, average: percent, average_std: percent}
    rows:
      - {method: Transformer-BC, lang: 1.00, cla: false, mgf: false, spatial: 71.8, spatial_std: 3.7, object: 71.0, object_std: 7.9, goal: 76.3, goal_std: 1.3, long: 24.2, long_std: 2.6}
      - {method: Distill-D, lang: 0.02, cla: false, mgf: false, spatial: 46.8, spatial_std: 2.8, object: 72.0, object_std: 6.5, goal: 63.8, goal_std: 2.5, long: 47.3, long_std: 4.1, libero_90: 49.9, libero_90_std: 1.0, average: 56.0, average_std: 3.4}
      - {method: MDT, lang: 0.02, cla: false, mgf: false, spatial: 66.0, spatial_std: 1.9, object: 85.2, object_std: 2.3, goal: 67.8, goal_std: 4.6, long: 65.0, long_std: 2.0, libero_90: 58.7, libero_90_std: 0.8, average: 68.5, average_std: 9.92}
      - {method: MDT, lang: 0.02, cla: true, mgf: false, spatial: 74.3, spatial_std: 0.8, object: 87.5, object_std: 2.7, goal: 71.5, goal_std: 3.5, long: 65.3, long_std: 2.1, libero_90: 66.9, libero_90_std: 1.7, average: 73.1, average_std: 8.81}
      - {method: MDT, lang: 0.02, cla: false, mgf: true, spatial: 67.5, spatial_std: 2.1, object: 87.5, object_std: 2.6, goal: 69.3, goal_std: 2.5, long: 63.0, long_std: 1.7, libero_90: 62.6, libero_90_std: 1.0, average: 70.0, average_std: 10.2}
      - {method: MDT, lang: 0.02, cla: true, mgf: true, spatial: 78.5, spatial_std: 1.5, object: 87.5, object_std: 0.9, goal: 73.5, goal_std: 2.0, long: 64.8, long_std: 0.3, libero_90: 67.2, libero_90_std: 1.1, average: 74.3, average_std: 9.13}

  "tab: masking rate MGF":
    caption: MGF masking rate; CALVIN D->D with MDT-V (avg. len.), LIBERO-Spatial with MDT (percent)
    keys: [mask_ratio]
    columns: {calvin_d_avg_len: instructions, calvin_d_avg_len_std: instructions,
              libero_spatial: percent, libero_spatial_std: percent}
    rows:
      - {mask_ratio: 0.5, calvin_d_avg_len: 3.7, calvin_d_avg_len_std: 0.04, libero_spatial: 67.8, libero_spatial_std: 0.3}
      - {mask_ratio: 0.75, calvin_d_avg_len: 3.72, calvin_d_avg_len_std: 0.05, libero_spatial: 67.5, libero_spatial_std: 0.2}
      - {mask_ratio: 1.0, calvin_d_avg_len: 3.68, calvin_d_avg_len_std: 0.03, libero_spatial: 63.7, libero_spatial_std: 0.3}

  "tab: prediction horizon MGF":
    caption: MGF foresight v; CALVIN ABCD->D with MDT-V (avg. len.), LIBERO-Spatial with MDT (percent)
    keys: [foresight]
    columns: {calvin_abcd_avg_len: instructions, calvin_abcd_avg_len_std: instructions,
              libero_spatial: percent, libero_spatial_std: percent}
    rows:
      - {foresight: 1, calvin_abcd_avg_len: 4.50, calvin_abcd_avg_len_std: 0.02, libero_spatial: 64.4, libero_spatial_std: 0.4}
      - {foresight: 3, calvin_abcd_avg_len: 4.52, calvin_abcd_avg_len_std: 0.02, libero_spatial: 67.5, libero_spatial_std: 0.2}
      - {foresight: 9, calvin_abcd_avg_len: 4.44, calvin_abcd_avg_len_std: 0.03, libero_spatial: 65.6, libero_spatial_std: 0.5}

  "tab: MT-ACT Ablations":
    caption: MT-ACT with and without MGF, CALVIN ABCD->D
    keys: [method]
    columns: {avg_len: instructions, avg_len_std: instructions}
    rows:
      - {method: MT-ACT, avg_len: 2.80, avg_len_std: 0.03}
      - {method: MT-ACT + MGF, avg_len: 4.03, avg_len_std: 0.08}
