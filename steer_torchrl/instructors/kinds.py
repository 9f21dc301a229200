"""Who teaches: the instructor kinds (a recipe's ``instructor.kind``, ``steer-torchrl record
--instructor``), and the one rule on them: a ``keyboard`` instructor is a person, in a window.

Imports nothing: the command line asks it before it chooses the video driver.

Examples:
    >>> from steer_torchrl.instructors.kinds import INSTRUCTORS, by_a_person
    >>> INSTRUCTORS, by_a_person("keyboard"), by_a_person("scripted")
    (('scripted', 'keyboard'), True, False)
"""

__all__ = ["INSTRUCTORS", "KEYBOARD", "SCRIPTED", "by_a_person"]

#: The scripted stand-ins for the human (they may read truth).
SCRIPTED = "scripted"
#: A person at the keyboard, in a window; also the instructor name a person's recording holds.
KEYBOARD = "keyboard"
#: Every kind, the default first.
INSTRUCTORS = (SCRIPTED, KEYBOARD)


def by_a_person(kind: str) -> bool:
    """Whether instructor ``kind`` is a person (a window, a display, sessions a person ends)."""
    return kind == KEYBOARD
