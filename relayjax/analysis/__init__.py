"""Analysis tools: what the paper's researchers look at, from saved agents and relay results.

- `q_detection`: Q(s, pi(s)) on failed vs passed relay states, with ROC-AUC (Table 2);
  `q_detection_report`: its records, the table and the value histograms.
- `tsne`: t-SNE maps of several agents' states, by agent and by relay outcome (Figure 1), and
  an STA pool over them (appendix).
- `ablations`: runners for the ablation tables (N_c, gamma, L_r, replay size, score, N_a) and
  the failure-definition tables (L', return thresholds) from one relay_matrix run.
- `plots`: the shared matplotlib helpers.

Each module but the report and plots is also a CLI: `python -m relayjax.analysis.<module> --help`.
"""
