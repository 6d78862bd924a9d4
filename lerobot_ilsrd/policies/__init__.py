"""The LeRobot policies, one LeRobot-style folder each (configuration_*, modeling_*, processor_*),
and what they share (`common`)."""
