"""What behaviour cloning and the stages write, saved for a test: the module's checkpoints in
their official layouts, by file name."""
import torch


def save_checkpoints(module, folder) -> dict[str, str]:
    paths = {}
    for name, obj in module.checkpoints({"test": True}).items():
        paths[name] = str(folder / name)
        torch.save(obj, paths[name])
    return paths
