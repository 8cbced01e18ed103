"""The simulation loop: the closed-loop rollout (`rollout`), its metrics and fall criterion
(`metrics`), support-polygon geometry (`support`), the process-wide compiled functions
(`engine`), cases (`cases`: dotted-key values onto parameters and scenario) and the padded
chunk evaluator (`batch`). Imports the plant and the controller, nothing above."""
