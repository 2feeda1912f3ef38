"""``open_sequence``: open any supported posed-sequence input as a FrameSequence.

Each layout is a (name, description, detect, opener) entry of ``LAYOUTS``; the first whose
``detect(path)`` is true opens the input. Other readers plug in with ``register_layout``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ..errors import InputError
from .frames import FrameSequence
from .scannet import open_scannet_sequence


@dataclass(frozen=True)
class Layout:
    name: str
    #: what the detector looks for, in words (shown when nothing matches)
    description: str
    detect: Callable[[Path], bool]
    opener: Callable[..., FrameSequence]


def _is_scannet_folder(path: Path) -> bool:
    # any of the layout's folders is enough: the reader then names what is missing
    return path.is_dir() and any((path / sub).is_dir() for sub in ("color", "pose", "intrinsic"))


LAYOUTS: list[Layout] = [
    Layout(
        name="scannet",
        description="a ScanNet-layout folder: color/ and pose/ subfolders and intrinsic/intrinsic_color.txt",
        detect=_is_scannet_folder,
        opener=open_scannet_sequence,
    ),
]


def register_layout(layout: Layout, *, first: bool = False) -> None:
    """Add a reader; ``first`` puts it ahead of the others (for more specific detectors)."""
    if first:
        LAYOUTS.insert(0, layout)
    else:
        LAYOUTS.append(layout)


def detect_layout(path: str | Path) -> Layout | None:
    """The first layout whose detector accepts ``path``, else None."""
    path = Path(path)
    for layout in LAYOUTS:
        if layout.detect(path):
            return layout
    return None


def reader_options_accepted(path: str | Path, options: dict[str, Any]) -> dict[str, Any]:
    """The subset of ``options`` that the reader of the layout at ``path`` takes as keyword
    arguments ({} when no layout is recognised): e.g. ``scale`` only for formats without metric scale."""
    import inspect

    layout = detect_layout(path)
    if layout is None:
        return {}
    accepted = set(inspect.signature(layout.opener).parameters)
    return {k: v for k, v in options.items() if k in accepted}


def open_sequence(path: str | Path, **kwargs: Any) -> FrameSequence:
    """Open the posed sequence at ``path`` with the reader of its layout; ``kwargs`` go to that
    reader (e.g. estimate_up=False). A path to a sequence's own subfolder (e.g. scene/color)
    opens the sequence. InputError when the path does not exist or no layout is recognised."""
    path = Path(path)
    if not path.exists():
        raise InputError("sequence not found", path)
    layout = detect_layout(path)
    if layout is None and path.is_dir() and path.name in ("color", "pose", "depth", "intrinsic"):
        parent_layout = detect_layout(path.parent)
        if parent_layout is not None:
            path, layout = path.parent, parent_layout
    if layout is None:
        looked_for = "; ".join(layout.description for layout in LAYOUTS)
        found = ""
        if path.is_dir():
            entries = sorted(p.name + ("/" if p.is_dir() else "") for p in path.iterdir() if not p.name.startswith("."))
            found = f"; found {', '.join(entries[:10]) + (' ...' if len(entries) > 10 else '') if entries else 'an empty folder'}"
        raise InputError(f"not a recognised posed-sequence input: looked for {looked_for}{found}", path)
    return layout.opener(path, **kwargs)


# ----------------------------------------------------------------------------------------------
# capture formats (core/io/transforms_json.py, colmap.py, stray.py, record3d.py, polycam.py,
# scanner3d_app.py, ios_logger.py): each converts to the engine's conventions


def _register_capture_formats() -> None:
    from .colmap import is_colmap_folder, open_colmap_sequence
    from .ios_logger import is_ios_logger_folder, open_ios_logger_sequence
    from .polycam import is_polycam_folder, open_polycam_sequence
    from .record3d import is_record3d_input, open_record3d_sequence
    from .scanner3d_app import is_scanner3d_folder, open_scanner3d_sequence
    from .stray import is_stray_folder, open_stray_sequence
    from .transforms_json import is_transforms_input, open_transforms_sequence

    for layout in (
        Layout("transforms.json", "a nerfstudio / instant-ngp transforms.json (the file or its folder)",
               is_transforms_input, open_transforms_sequence),
        Layout("colmap", "a COLMAP sparse model (cameras, images, points3D .bin/.txt; here or in sparse/0, text/)",
               is_colmap_folder, open_colmap_sequence),
        Layout("stray", "a Stray Scanner folder (rgb.mp4, odometry.csv, camera_matrix.csv)",
               is_stray_folder, open_stray_sequence),
        Layout("record3d", "a Record3D capture (.r3d file, its unzipped folder, or an EXR + JPG export)",
               is_record3d_input, open_record3d_sequence),
        Layout("polycam", "a Polycam raw-data export (keyframes/images, keyframes/cameras)",
               is_polycam_folder, open_polycam_sequence),
        Layout("3d_scanner_app", "a 3D Scanner App export (frame_XXXXX.jpg + frame_XXXXX.json)",
               is_scanner3d_folder, open_scanner3d_sequence),
        Layout("ios_logger", "an ios_logger capture (Frames.m4v, Frames.txt, ARposes.txt)",
               is_ios_logger_folder, open_ios_logger_sequence),
    ):
        if all(existing.name != layout.name for existing in LAYOUTS):
            register_layout(layout)


_register_capture_formats()
