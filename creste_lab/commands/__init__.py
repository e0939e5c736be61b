"""The stage commands that wire a data source into the stages: ``creste-lab train-reward``, ``counterfactuals``,
``active-learning``, ``eval-reward`` (:mod:`~creste_lab.commands.reward`) and ``run``, ``train-runtime-weights``
(:mod:`~creste_lab.commands.runtime`).

The stages themselves (``labels``, ``encoder``, ``reward``, ``planning``, ``runtime``, ``data``) never import the
embedded world (:mod:`creste_lab.sim`); this layer, like ``eval`` and the demo, may. It picks the source — the
world's areas and its simulated operator, or a CODa-layout folder of the user's own drives with a person's labels —
and hands the stages what they take: demonstration windows, an annotator or none, frames.
"""
