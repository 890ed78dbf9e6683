"""The supervisor: scene, planner, trajectory, controller, safety layer, FSM and loop."""
