"""VRD's parts, each a plain ``nn.Module``: VectorNet encoder, RSSM, kinematic head, TNT planner."""
