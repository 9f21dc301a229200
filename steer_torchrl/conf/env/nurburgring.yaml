# Race circuit without inner lane marks, with a hairpin.
game:
  track: nurburgring
cruise_kmh: 50.0
network_input: false
