import os

# pygame-ce renders black frames under "dummy"; the keyboard instructor needs "offscreen".
os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")


def random_nets(directory, threshold: float) -> dict[str, str]:
    """Randomly initialised P, R, S artifacts (seed 3) in ``directory``; S's stored threshold
    ``threshold`` (2 makes every state unsafe; 0.05 splits S's random scores)."""
    import torch

    from steer_torchrl.artifacts import save_network
    from steer_torchrl.models import PaperCNN

    torch.manual_seed(3)
    return {
        name: str(save_network(PaperCNN(head=head), directory / f"{name}.pt", stage, extra=extra))
        for name, head, stage, extra in (
            ("policy", "policy", "imitation", {}),
            ("reward", "reward", "reward_induction", {}),
            ("safety", "safety", "safety", {"threshold": threshold}),
        )
    }
