"""PDM-Closed (Dauner et al., tuplan_garage): the rule-based baseline of nuPlan's leaderboard.

``PDMClosedPlanner`` follows the route centreline with 15 IDM proposals (3 lateral offsets × 5
target speeds), simulates them with nuPlan's LQR + bicycle, scores them with nuPlan's metrics and
drives the best one; ``PDMConfig`` holds tuplan_garage's ``pdm_closed_planner.yaml``.
"""

from diffplan.planning.pdm.config import EmergencyBrakeConfig, PDMConfig, PDMScorerConfig
from diffplan.planning.pdm.observation import PDMObservation, build_observation
from diffplan.planning.pdm.planner import PDMClosedPlanner, PDMStep
from diffplan.planning.pdm.proposals import ProposalGenerator, ProposalPath, Proposals, proposal_paths
from diffplan.planning.pdm.scorer import EgoRollouts, PDMScores, ScoringMap, score_proposals

__all__ = [
    "EgoRollouts",
    "EmergencyBrakeConfig",
    "PDMClosedPlanner",
    "PDMConfig",
    "PDMObservation",
    "PDMScorerConfig",
    "PDMScores",
    "PDMStep",
    "ProposalGenerator",
    "ProposalPath",
    "Proposals",
    "ScoringMap",
    "build_observation",
    "proposal_paths",
    "score_proposals",
]
