"""The scene list a server offers: the built-in families, a folder's logs, their labels."""

from __future__ import annotations

from pathlib import Path


def default_scenes() -> dict[str, str]:
    from core.synth import EXTRA_FAMILIES, FAMILIES

    out = {f"synth:{i} ({name})": f"synth:{i}" for i, name in enumerate(FAMILIES)}
    for k, name in enumerate(EXTRA_FAMILIES, len(FAMILIES)):  # outside the seed cycle
        out[f"synth:{k} ({name})"] = f"synth:{k}?family={name}"
    return out


def scene_label(uri: str) -> str:
    """What the Scene dropdown shows for `uri`: a synthetic scene with its family
    ("synth:27 (cut_in)"), a file by its name and where it is from ("x.pkl (scenarionet)",
    "a.mcap"), never a long path cut off."""
    from core.synth import family_of

    scheme, sep, rest = uri.partition(":")
    if sep and scheme == "synth":
        seed, _, query = rest.partition("?")
        family = query.partition("family=")[2] if "family=" in query else None
        try:
            return f"synth:{int(seed)} ({family or family_of(int(seed))})"
        except ValueError:
            return uri
    if sep and len(scheme) > 1 and "/" not in scheme:  # scenarionet:/path, av2:/path, ...
        return f"{Path(rest).name or rest} ({scheme})"
    return Path(uri).name or uri


def scenes_from(uris: list[str], scenes_dir: Path | None) -> dict[str, str]:
    out: dict[str, str] = {}
    for u in uris:
        label = scene_label(u)
        out[label if label not in out else u] = u  # two files of one name keep their URIs
    if scenes_dir is not None:
        for p in sorted(Path(scenes_dir).glob("*.mcap")):
            out[p.name if p.name not in out else str(p)] = str(p)
    return out or default_scenes()
