"""A daemon config derived from the embedded default, config/default.toml: `key = value` lines
replaced (values are TOML literals). Every key must exist there, so a renamed key is an error
instead of being ignored. Shared by the bridge and the Python tests (which import it by path:
it needs nothing beyond the standard library)."""
import os

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def write(path, values: dict) -> str:
    seen, lines = set(), []
    for line in open(os.path.join(REPO, "config", "default.toml")).read().splitlines():
        key = line.split("=")[0].strip()
        if "=" in line and key in values and not line.startswith("#"):
            lines.append(f"{key} = {values[key]}")
            seen.add(key)
        else:
            lines.append(line)
    if seen != set(values):
        raise ValueError(f"config/default.toml lacks keys {sorted(set(values) - seen)}")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")
    return str(path)
