"""The camera textures under models/textures/: photographs for the cabin's surfaces, seeded noise
for the robot and the shifter handle, and LICENSES.md naming each photo's source and licence.

The cabin's photos are scikit-image's material samples (``skimage.data.brick``, ``grass``,
``gravel``; CC0, as each function's docstring states), tiled with mirrored copies (no seams),
scaled so the grain has the size of the real material's, high-passed (no lighting gradient of
the photo), and tinted: grained plastic on the dashboard and console, rubber on the wheel, the
floor mat and the pedals, a woven fabric on the seat. The dashboard's top, the firewall and the
roof stay uniform on purpose, so red holes appear where real stereo fails too.

scikit-image is a development dependency here: the generated PNGs are committed, so only
``python -m models.make_models`` needs it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

TEXTURES = Path(__file__).resolve().parent / "textures"
# Side (px) of the noise textures. 256 renders ~25% faster than 512 in VTK here, with the same
# stereo yield.
TEXTURE_SIZE = 256


@dataclass(frozen=True)
class Photo:
    """A scikit-image sample photo and what its docstring says of where it comes from."""

    function: str           # skimage.data.<function>
    source: str             # where scikit-image took it from
    licence: str


PHOTOS = {
    "brick": Photo("brick", "https://cc0textures.com/view.php?tex=Bricks25", "CC0"),
    "grass": Photo("grass", "https://www.deviantart.com/linolafett/art/Grass-01-434853879",
                   "CC0"),
    "gravel": Photo("gravel", "https://cc0textures.com/view.php?tex=Gravel04", "CC0"),
}


@dataclass(frozen=True)
class PhotoTexture:
    """How one texture is made from a photo. The SDF's diffuse colour multiplies it in the
    camera image (and is what Meshcat shows), so the texture carries the grain and a tint."""

    photo: str                      # key of PHOTOS
    material: str                   # what it should look like (LICENSES.md)
    size: tuple[int, int]           # (width, height) px; the face's aspect, so grain is round
    tiles: tuple[int, int]          # photos across and down (mirrored copies)
    level: float                    # mean grey level (0-255) before the tint
    contrast: float                 # std-dev relative to the level
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)   # RGB gains
    blur: float = 0.0               # px Gaussian σ after scaling (softens stones into grain)
    rotate: bool = False            # turn the photo by 90°


CABIN = {
    # Dashboard face, 1.4 m x 0.34 m: fine stippled plastic.
    "dash_panel": PhotoTexture("gravel", "grained dark plastic", (1024, 256), (8, 2), 170,
                               0.30, (0.97, 1.0, 1.05), blur=0.8),
    # Centre console, steering column and hub: the same plastic, coarser.
    "console": PhotoTexture("gravel", "grained plastic (console, column, hub)", (256, 256),
                            (1, 1), 170, 0.30, (0.97, 1.0, 1.05), blur=1.0),
    # Rim wrap, once around the rim (1.07 m) and the tube (0.1 m): rubber.
    "wheel_grip": PhotoTexture("grass", "rubber grip", (1600, 160), (10, 1), 180, 0.35,
                               (1.0, 0.98, 0.95), rotate=True),
    "pedal_rubber": PhotoTexture("gravel", "rubber pedal pad", (256, 256), (2, 2), 170, 0.35,
                                 (1.0, 0.98, 0.96)),
    "floor_mat": PhotoTexture("gravel", "rubber floor mat", (512, 512), (4, 4), 150, 0.35,
                              (1.0, 0.98, 0.96), blur=0.6),
    # Seat cushion: a fine weave (the brick pattern at a tenth of its size).
    "seat_fabric": PhotoTexture("brick", "woven fabric", (256, 256), (4, 4), 170, 0.30,
                                (0.85, 0.92, 1.1)),
}

# Seeded multi-scale noise, as before the photos: the robot and the shifter handle. Drawn in
# the first generator's order (the cabin's names too), so these files are unchanged.
NOISE_ORDER = ("dash_panel", "wheel_grip", "shifter_brown", "pedal_rubber", "robot_knee",
               "robot_arm", "console")
NOISE = {"shifter_brown": (200, 0.35), "robot_knee": (200, 0.30), "robot_arm": (200, 0.30)}
NOISE_SEED = 2013


def noise_texture(rng: np.random.Generator, size: int, grey: int, contrast: float) -> np.ndarray:
    """Multi-scale blob noise around a grey level: features at several scales for matching."""
    acc = np.zeros((size, size), np.float32)
    for cells, weight in ((8, 0.5), (32, 0.8), (96, 1.0), (size // 2, 0.6)):
        small = rng.standard_normal((cells, cells)).astype(np.float32)
        acc += weight * cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    acc = (acc - acc.mean()) / (acc.std() + 1e-6)
    grey_img = np.clip(grey * (1.0 + contrast * acc), 0, 255).astype(np.uint8)
    return np.repeat(grey_img[:, :, None], 3, axis=2)


def load_photo(name: str) -> np.ndarray:
    """The photo as float32 grey; checks that scikit-image still states the recorded licence."""
    import skimage.data

    fn = getattr(skimage.data, PHOTOS[name].function)
    if "CC0" not in (fn.__doc__ or ""):
        raise RuntimeError(f"skimage.data.{name}'s docstring no longer states a CC0 licence; "
                           "check it before shipping the texture")
    image = fn()
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return image.astype(np.float32)


def photo_texture(photo: np.ndarray, spec: PhotoTexture) -> np.ndarray:
    """BGR uint8 texture: the photo tiled (mirrored), scaled to spec.size, high-passed,
    normalised to spec.level ± spec.contrast, tinted."""
    p = np.rot90(photo) if spec.rotate else photo
    row = np.concatenate([p if i % 2 == 0 else p[:, ::-1] for i in range(spec.tiles[0])], axis=1)
    tiled = np.concatenate([row if j % 2 == 0 else row[::-1] for j in range(spec.tiles[1])],
                           axis=0)
    w, h = spec.size
    img = cv2.resize(np.ascontiguousarray(tiled), (w, h), interpolation=cv2.INTER_AREA)
    # High-pass: the photo's own lighting would otherwise shade the panel.
    img = img - cv2.GaussianBlur(img, (0, 0), max(w, h) / 16, borderType=cv2.BORDER_REFLECT)
    if spec.blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), spec.blur, borderType=cv2.BORDER_REFLECT)
    img = (img - img.mean()) / (img.std() + 1e-6)
    grey = spec.level * (1.0 + spec.contrast * img)
    rgb = np.stack([grey * t for t in spec.tint], axis=2)
    return cv2.cvtColor(np.clip(rgb, 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR)


def licences_text() -> str:
    lines = ["# Texture sources and licences", "",
             "Generated by `models/textures.py` (run `python -m models.make_models`).", "",
             "| file | looks like | made from | source | licence |", "|---|---|---|---|---|"]
    for name, spec in CABIN.items():
        photo = PHOTOS[spec.photo]
        lines.append(f"| {name}.png | {spec.material} | `skimage.data.{photo.function}()`, "
                     f"tiled, scaled, high-passed, tinted | {photo.source} | {photo.licence} |")
    for name in NOISE:
        lines.append(f"| {name}.png | (the robot, the shifter handle) | seeded noise "
                     f"(seed {NOISE_SEED}) | generated here | as the project |")
    lines += ["", "The photos' licences are as stated in scikit-image's docstrings of "
              "`skimage.data.brick`, `grass` and `gravel` (\"licensed under the Creative "
              "Commons CC0 License\").", ""]
    return "\n".join(lines)


def make_textures() -> dict[str, str]:
    """Writes every texture PNG and LICENSES.md; returns name -> path relative to models/."""
    TEXTURES.mkdir(exist_ok=True)
    out = {}
    rng = np.random.default_rng(NOISE_SEED)
    noise_specs = {"dash_panel": (190, 0.40), "wheel_grip": (210, 0.45),
                   "pedal_rubber": (190, 0.45), "console": (190, 0.35), **NOISE}
    for name in NOISE_ORDER:
        image = noise_texture(rng, TEXTURE_SIZE, *noise_specs[name])
        if name in NOISE:
            cv2.imwrite(str(TEXTURES / f"{name}.png"), image)
            out[name] = f"textures/{name}.png"
    photos = {key: load_photo(key) for key in {s.photo for s in CABIN.values()}}
    for name, spec in CABIN.items():
        cv2.imwrite(str(TEXTURES / f"{name}.png"), photo_texture(photos[spec.photo], spec))
        out[name] = f"textures/{name}.png"
    (TEXTURES / "LICENSES.md").write_text(licences_text())
    return out
