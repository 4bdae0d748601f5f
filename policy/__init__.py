"""The CCQ policy layer, below the roles: the network, its features, the checkpoint format and the shipped
checkpoints, the pathfinders that run it, the rollout the AP uses, and the training that makes the checkpoints
(docs/ccq.md). robot and edge both use it; it uses only common."""
