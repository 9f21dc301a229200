# Race circuit without inner lane marks (imitation and safety data in the paper).
game:
  track: imola
cruise_kmh: 50.0
network_input: false
