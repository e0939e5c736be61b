"""Reward learning: MS-FCN r_φ, soft value iteration, counterfactual MaxEnt IRL and the active loop.

Modules, in pipeline order:

- :mod:`~creste_lab.reward.config` — reward grid derivation (:func:`reward_grid`) and the stage's configs/presets;
- :mod:`~creste_lab.reward.bev_inputs` — structured BEV maps from ground-truth rasters (the world, a sequence's crop);
- :mod:`~creste_lab.reward.demos` — expert windows, the §1.4 filter, trajectory rasterisation;
- :mod:`~creste_lab.reward.msfcn` — the multi-scale FCN reward;
- :mod:`~creste_lab.reward.mdp` — soft value iteration and state visitation (fast + reference kernels);
- :mod:`~creste_lab.reward.irl` — the counterfactual IRL loss, penalties and one training step;
- :mod:`~creste_lab.reward.train` — the training loop, safetensors checkpoints, metrics CSV;
- :mod:`~creste_lab.reward.counterfactuals` — paper and reference candidate generators;
- :mod:`~creste_lab.reward.annotations` / :mod:`~creste_lab.reward.annotator` — label store, the annotator protocol and
  the simulated operator;
- :mod:`~creste_lab.reward.active` — Phases I–III;
- :mod:`~creste_lab.reward.evaluate` — expert match, counterfactual ranking, regret;
- :mod:`~creste_lab.reward.distill` — a reward fitted to another reward's maps (the runtime reward's recipe).

Nothing here imports the embedded world (the ``sim`` package): its expert routes are one demonstration source
(``sim.demos.build_demo_set``), a recorded drive another (:func:`~creste_lab.reward.demos.sequence_demo_set`); the
commands that wire either into these stages are :mod:`creste_lab.commands.reward`.
"""
