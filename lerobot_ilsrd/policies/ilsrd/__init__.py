"""`ilsrd`: IL-SRD (anchored decoder target, temporal aggregation) on LeRobot ACT's layers."""
