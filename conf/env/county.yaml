# The paper's RL track: four lanes with marks, designated lane = second from the right.
game:
  track: county
network_input: false
