# The scripted stand-ins for the human (they read truth; they produce only keys and labels).
kind: scripted
