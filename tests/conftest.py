import os

# pygame-ce renders black frames under "dummy"; the keyboard instructor needs "offscreen".
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
