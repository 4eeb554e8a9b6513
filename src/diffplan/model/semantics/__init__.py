"""LLM scene semantics (paper §III-C): prompt + navigation instructions + scene tokens -> LLM -> F_sem,
alignment pretraining, the frozen-LLM feature cache and the complexity-aware asynchronous scheduler.

Stages (SPEC §8): (1) alignment — a separate scene encoder (its own ``PlannerModel`` encoder), the
scene projection, the LLM and the feature adapter are trained on the five alignment heads;
(2) everything of stage 1 is frozen, F_sem is computed once per dataset sample (``cache``) and the
planner (M3 / M3*) trains on the cached feature; in closed loop the scheduler decides when the frozen
LLM runs again and the planner reuses the last feature in between.

Import the submodules directly; this package file imports nothing heavy (``transformers`` only loads
with ``llm`` / ``encoder``).
"""
