"""Online deployment: world, planner (and later LLM) nodes as separate processes over Cyclone DDS.

- ``config``: the frozen DeployConfig (domain, namespace, rates, deadlines, limits), topic names,
  ScenarioRef / ScenarioLibrary (nodes exchange a map *reference* and load the map locally);
- ``messages``: ROS 2-compatible IDL types, lossless encode/decode, validation and admission;
- ``dds``: the loopback-only Cyclone DDS participant, writers and validating readers;
- ``world_node``: real-time 10 Hz closed-loop simulation (reactive agents, LQR + bicycle);
- ``planner_node``: any planner by name on a 5 Hz timer, with the semantic-feature hook;
- ``remote``: RemotePlanner (just another planner) and the planner server;
- ``launch``: the process launcher; ``sil``: runs, scores and reports SIL runs.

Topics (below ``rt/[namespace/]``): ``diffplan/world/{ego_state,objects,traffic_lights,route}``,
``diffplan/planner/{trajectory,status}``, ``diffplan/llm/semantic_feature``, and
``diffplan/remote/{init,step,control,reply}``. The LLM node (issue #7) does not exist yet: its topic,
message type and the planner node's "newest valid feature, or none" rule are in place, and the
launcher takes it as one more NodeSpec.
"""
