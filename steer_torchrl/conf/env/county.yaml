# The paper's RL track: four lanes with marks, designated lane = second from the right.
game:
  track: county
cruise_kmh: 50.0
network_input: false
