"""The env ids the family tests go through: every family outside Meta-World, and one of each Meta-World kind."""

NON_METAWORLD_IDS = [
    "sb3_elue/PointGoal-v0",
    "sb3_elue/PointRotation-v0",
    "sb3_elue/HalfCheetahVel-v0",
    "sb3_elue/AntFwdBack-v0",
    "sb3_elue/HumanoidDir-v0",
    "sb3_elue/HopperRandParams-v0",
    "sb3_elue/Walker2dRandParams-v0",
]
METAWORLD_IDS = ["sb3_elue/ML1-reach-v3", "sb3_elue/ML10", "sb3_elue/ML45"]
