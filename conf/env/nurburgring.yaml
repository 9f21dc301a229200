# Race circuit without inner lane marks, with a hairpin.
game:
  track: nurburgring
network_input: false
