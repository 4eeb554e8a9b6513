"""UrbanDriver (Scheel et al., "Urban Driver: Learning to Drive from Real-world Demonstrations Using
Policy Gradients", CoRL 2021; woven-planet/l5kit ``l5kit/planning/vectorized/``) on our features.

``PlannerModelConfig.architecture = "urbandriver"`` makes ``PlannerModel`` hold an ``UrbanDriver``
(``planner``): the vectorised policy (``network``) on l5kit's polylines of the scene (``frames``),
trained closed loop through a differentiable ego rollout; its ``UrbanDriverOutput`` is a
``PlannerOutput`` that training (``model.losses.unroll_losses``), ``LearnedPlanner`` and ``post=pdm``
take unchanged. What is UrbanDriver's and what is ours: docs/baselines.md.
"""

from diffplan.model.urbandriver.planner import UrbanDriver, UrbanDriverOutput

__all__ = ["UrbanDriver", "UrbanDriverOutput"]
