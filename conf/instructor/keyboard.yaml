# A person at the keyboard teaches: every recording stage opens a window (a display is needed).
#   record_demos:  drive with Left/Right (the cruise control holds the speed)
#   record_reward: P drives; hold G while the state is good, B while it is bad
#   record_safety: drive, alternating edge conditions and safe driving; hold B while unsafe
# P pauses, Esc ends a session early: its file is kept, and rerunning the recipe records only
# the rest of the stage's record.*_frames budget, into a second file of the same stage.
kind: keyboard
scale: 2
