"""Backbone presets (manifests/backbones.json) and where each one's directory is found, offline.

A preset names one of: a real Hugging Face model (`hf_id`, looked up in a local directory or the HF cache, never
downloaded), the random tiny built locally from a seed (`tiny`), or a backbone shipped in this repository
(`shipped`). Imports neither torch nor transformers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.common.errors import InputError
from pipeline.vlm.backbone_dir import TINY_RANDOM_FILE, is_backbone_dir

REPO_ROOT = Path(__file__).resolve().parents[2]
PRESETS_PATH = REPO_ROOT / "manifests" / "backbones.json"
RANDOM_TINY = "tiny-random"  # the preset whose weights are drawn from a seed (pipeline.vlm.tiny)
# the default of `extract` and `tune-qformer`: the aligned tiny, whose latents the demo preset's match features read
DEFAULT_BACKBONE = "tiny-aligned-1800"


@dataclass(frozen=True)
class BackbonePreset:
    name: str
    family: str  # 't5' (encoder-decoder FlanT5) or 'llama' (decoder-only Vicuna)
    d_model: int  # LLM hidden width = latent width
    vision_hidden: int  # ViT width (EVA-CLIP ViT-g: 1408)
    num_query_tokens: int  # Q-former queries = image tokens per view
    hf_id: str | None = None  # Hugging Face repo id (real presets)
    seed: int = 0  # tiny only: initialisation seed
    tiny: dict | None = None  # random tiny only: layer sizes (manifests/backbones.json)
    shipped: str | None = None  # a backbone directory in this repository (the pretrained tiny), repo-relative

    def __post_init__(self) -> None:
        if self.family not in ("t5", "llama"):
            raise ValueError(f"preset {self.name}: family must be 't5' or 'llama', got {self.family!r}")
        if min(self.d_model, self.vision_hidden, self.num_query_tokens) < 1:
            raise ValueError(f"preset {self.name}: sizes must be positive")
        if sum(x is not None for x in (self.hf_id, self.tiny, self.shipped)) != 1:
            raise ValueError(
                f"preset {self.name}: exactly one of hf_id (real), tiny (built locally) and shipped (in the repo) is set"
            )


def load_presets(path: Path = PRESETS_PATH) -> dict[str, BackbonePreset]:
    from pipeline.common.jsonio import read_json

    data = read_json(path)
    try:
        return {name: BackbonePreset(name=name, **spec) for name, spec in data["presets"].items()}
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(path, f"invalid backbone presets ({e})") from None


def get_preset(name: str) -> BackbonePreset:
    presets = load_presets()
    if name not in presets:
        raise InputError(PRESETS_PATH, f"unknown backbone '{name}'; known: {', '.join(presets)}")
    return presets[name]


def resolve_backbone(name: str, backbone_path: str | Path | None = None) -> Path:
    """The local directory of a backbone: `name` is a preset or a backbone directory (e.g. written by
    `navgpt2 tune-qformer`). `tiny-random` is built once into its cache dir; `tiny` is the pretrained tiny shipped in
    the repository; real presets are looked up in `backbone_path` (the model dir itself, or `DIR/{name}`, or
    `DIR/{repo name}`), then in the HF cache (offline)."""
    if name not in load_presets() and is_backbone_dir(name):
        return Path(name)
    preset = get_preset(name)
    if preset.shipped is not None:
        if backbone_path is not None:  # given but unusable: never fall back to the shipped weights in silence
            if not is_backbone_dir(backbone_path):
                raise InputError(backbone_path, "--backbone-path is not a backbone directory (no config.json)")
            return Path(backbone_path)
        out = REPO_ROOT / preset.shipped
        if not (out / "config.json").is_file():
            raise InputError(out, f"the shipped '{name}' backbone is missing (re-create it: navgpt2 pretrain-tiny)")
        return out
    if preset.tiny is not None:
        if backbone_path is not None and (Path(backbone_path) / "config.json").is_file():
            return Path(backbone_path)
        from pipeline.vlm.tiny import build_tiny_backbone, tiny_cache_dir

        out = Path(backbone_path) if backbone_path is not None else tiny_cache_dir(preset.seed)
        if not (out / "config.json").is_file():
            build_tiny_backbone(out, seed=preset.seed)
        return out
    return _find_real(preset, backbone_path)


def _find_real(preset: BackbonePreset, backbone_path: str | Path | None) -> Path:
    """A real preset's directory: in `backbone_path` (itself, `DIR/{name}`, `DIR/{repo name}`), then the HF cache."""
    looked: list[str] = []
    if backbone_path is not None:
        base = Path(backbone_path)
        for cand in (base, base / preset.name, base / preset.hf_id.split("/")[-1]):
            if (cand / "config.json").is_file():
                return cand
            looked.append(str(cand))
    from huggingface_hub import constants, try_to_load_from_cache

    hit = try_to_load_from_cache(preset.hf_id, "config.json")
    if isinstance(hit, str):
        return Path(hit).parent
    looked.append(f"{constants.HF_HUB_CACHE} ({preset.hf_id})")
    raise InputError(
        backbone_path if backbone_path is not None else constants.HF_HUB_CACHE,
        f"backbone '{preset.name}' not found; looked in {'; '.join(looked)}; download {preset.hf_id} on a machine "
        "with internet (hf download) and pass --backbone-path DIR",
    )


def aligned_latents(backbone_dir: str | Path) -> bool:
    """Whether a backbone's view latents and instruction-word latents lie in one space, which the view-instruction
    match features (`policy.match_bins`) read. A real InstructBLIP: yes, the Q-former output is projected into the
    LLM's input space (Dai et al. 2023); a `pretrain-tiny` dir: only if trained with the alignment loss
    (`align_weight` > 0 in its recipe); a random `tiny-random` build: no; a stage-1 dir: as its base."""
    from pipeline.common.jsonio import read_json
    from pipeline.store.provenance import stage1_base
    from pipeline.vlm.backbone_dir import PRETRAIN_FILE

    base = stage1_base(backbone_dir) or Path(backbone_dir)
    if (base / PRETRAIN_FILE).is_file():
        meta = read_json(base / PRETRAIN_FILE)
        pretrain = meta.get("pretrain") if isinstance(meta, dict) else None
        recipe = pretrain.get("recipe") if isinstance(pretrain, dict) else None
        weight = recipe.get("align_weight") if isinstance(recipe, dict) else None
        if weight is not None and not isinstance(weight, (int, float)):
            raise InputError(
                base / PRETRAIN_FILE, f"expected a number, got {weight!r}", field="pretrain.recipe.align_weight"
            )
        return bool(weight) and weight > 0
    return not (base / TINY_RANDOM_FILE).is_file()


def store_has_aligned_latents(manifest: dict) -> bool:
    """`aligned_latents` of a store's manifest; a store extracted before the manifest recorded it is judged by its
    backbone preset's name (an unknown directory counts as not aligned: re-extract to record it)."""
    if "aligned_latents" in manifest:
        return manifest["aligned_latents"] is True
    preset = load_presets().get(str((manifest.get("backbone") or {}).get("name")))
    if preset is None or preset.tiny is not None:
        return False
    return preset.hf_id is not None or aligned_latents(REPO_ROOT / preset.shipped)
