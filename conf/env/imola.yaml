# Race circuit without inner lane marks (imitation and safety data in the paper).
game:
  track: imola
network_input: false
