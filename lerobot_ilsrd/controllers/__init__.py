"""Controllers behind one registry (`registry.CONTROLLERS`): the MPC expert and PD law (in
`dataset_tools`), PID, learned LeRobot policies and the RL actors — used by the recorder, DAgger
and the benchmark."""
