"""Online deployment: world, planner and LLM nodes as separate processes over Cyclone DDS.

- ``config``: the frozen DeployConfig (domain, namespace, rates, deadlines, limits), topic names,
  ScenarioRef / ScenarioLibrary (nodes exchange a map *reference* and load the map locally);
- ``messages``: ROS 2-compatible IDL types, lossless encode/decode, validation and admission;
- ``dds``: the loopback-only Cyclone DDS participant, writers and validating readers;
- ``world_node``: real-time 10 Hz closed-loop simulation (reactive agents, LQR + bicycle);
- ``planner_node``: any planner by name on a 5 Hz timer, with the semantic-feature hook;
- ``llm_node``: the scheduler and the frozen LLM of an LLM run, publishing semantic features only
  on the steps the schedule calls the LLM;
- ``remote``: RemotePlanner (just another planner) and the planner server;
- ``launch``: the process launcher; ``sil``: runs, scores and reports SIL runs.

Topics (below ``rt/[namespace/]``): ``diffplan/world/{ego_state,objects,traffic_lights,route}``,
``diffplan/planner/{trajectory,status}``, ``diffplan/llm/semantic_feature``, and
``diffplan/remote/{init,step,control,reply}``. The planner node keeps the newest valid feature of
the episode and hands it (or None when there is none or it is older than ``feature_max_age_s``)
with its age to a planner that has ``set_semantic_feature`` (the learned planner); the LLM node is
one more NodeSpec for the launcher (``diffplan sil --llm LLM_RUN [--schedule NAME]``), restarted
like the planner when it dies.
"""
