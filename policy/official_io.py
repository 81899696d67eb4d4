"""Official NavGPT-2 checkpoints in and out: `import-official policy` and `export-official`.

Import reads the layout the official `Seq2SeqAgent.save` writes ({'NavGPT': {'epoch', 'state_dict',
'optimizer'}, 'critic': ...}) with `torch.load(weights_only=True)` (a pickle that needs code to run is refused),
or a bare state dict (.pt, or .safetensors under the official names); strips DDP's `module.`; infers the
architecture from the shapes (hidden, FFN, layer counts, step table, query count, LLM width; dynamic fusion iff
the local/fuse keys are there). `heads` is not in any shape: it is an argument (official default 12).

Binding: our checkpoints are tied to a latent store (`check_store`); an official one is not, so the import takes
the store it is to run on and records that store's identity and width, refusing a store whose width is not the
checkpoint's LLM width. Whether the store's latents are the official VLM's is the user's claim, not checked.

The never-read official keys (`OFFICIAL_UNREAD`) are carried in the run's checkpoint (`checkpoint.CARRIED`), and
the official key order and epoch in its metadata, so export gives back the same names, order and bits. Export
of a checkpoint trained here re-creates the never-read keys at the official init. The critic and the optimizer
state are not imported; export writes an AdamW(lr=1e-5) state with no steps, as a fresh official agent saves.
"""

from __future__ import annotations

import hashlib
import io
from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from torch import Tensor, nn

from pipeline.common.errors import InputError
from pipeline.common.jsonio import atomic_write_bytes, atomic_write_json, check_input_file
from pipeline.common.torch_file import load_torch_file
from pipeline.store.latents import LatentStore
from pipeline.vlm.backbone_dir import check_out_dir, replace_dir
from policy.checkpoint import BEST, CARRIED, read_weights, save_weights, write_config
from policy.config import TrainConfig
from policy.official import DDP_PREFIX, OFFICIAL_LOCAL, OFFICIAL_UNREAD, official_config
from policy.official_model import OfficialGASAPolicy

MARKER = "import-official.json"
DEFAULT_HEADS = 12  # the official num_attention_heads (BERT-base)
UNREAD_SHAPES = {  # never-read official keys: name -> shape (H = hidden); vp_pos_embeddings is 768 hard-coded
    "img_embeddings.nav_type_embedding.weight": (2, "H"),
    "llm.vp_pos_embeddings.0.weight": (768, 14),
    "llm.vp_pos_embeddings.0.bias": (768,),
    "llm.vp_pos_embeddings.1.weight": (768,),
    "llm.vp_pos_embeddings.1.bias": (768,),
}


def _listed(keys, n: int = 8) -> str:
    keys = sorted(keys)
    return ", ".join(keys[:n]) + (f" and {len(keys) - n} more" if len(keys) > n else "")


def read_official(path: Path) -> tuple[dict[str, Tensor], int | None]:
    """(state dict without `module.`, epoch or None) of an official checkpoint file; InputError otherwise."""
    check_input_file(path, "an official checkpoint")
    if path.suffix == ".safetensors":
        try:
            state, epoch = st_load(path.read_bytes()), None
        except (SafetensorError, ValueError) as e:
            raise InputError(path, f"not a safetensors file ({e})") from None
    else:
        raw = load_torch_file(path, "an official checkpoint")
        nav = raw.get("NavGPT") if isinstance(raw, dict) else None
        if isinstance(nav, dict) and isinstance(nav.get("state_dict"), dict):
            state, epoch = nav["state_dict"], nav.get("epoch")
        elif isinstance(raw, dict) and raw and all(isinstance(v, Tensor) for v in raw.values()):
            state, epoch = raw, None
        else:
            raise InputError(path, "expected the official layout {'NavGPT': {'epoch', 'state_dict', ...}}")
        if epoch is not None and (isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 1):
            raise InputError(path, f"NavGPT.epoch must be a positive integer, got {epoch!r}", field="epoch")
    bad = sorted(str(k) for k, v in state.items() if not isinstance(k, str) or not isinstance(v, Tensor))
    if bad:
        raise InputError(path, f"state_dict holds non-tensor entries: {_listed(bad)}", field="state_dict")
    return {k.removeprefix(DDP_PREFIX): v.detach() for k, v in state.items()}, epoch


def check_official(path: Path, state: Mapping[str, Tensor], heads: int) -> OfficialGASAPolicy:
    """The `OfficialGASAPolicy` the state dict describes, holding its weights; missing, unknown or mis-shaped
    keys are one InputError listing them."""
    dynamic = any(k.startswith(OFFICIAL_LOCAL) for k in state)
    try:
        cfg, d_llm = official_config(state, heads, dynamic)
    except KeyError as e:
        raise InputError(path, f"not an official NavGPT-2 state dict: missing key {e.args[0]}") from None
    except InputError as e:  # PolicyConfig refuses the inferred widths (hidden not a multiple of heads, ...)
        raise InputError(path, f"cannot build the official policy with --heads {heads} ({e.what})") from None
    except (ValueError, IndexError) as e:
        raise InputError(path, f"cannot build the official policy ({e})") from None
    model = OfficialGASAPolicy(cfg, d_llm)
    want = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    read = {k: v for k, v in state.items() if not k.startswith(OFFICIAL_UNREAD)}
    missing, unknown = set(want) - set(read), {k for k in state if k not in want and k not in UNREAD_SHAPES}
    if missing or unknown:
        parts = [f"missing keys: {_listed(missing)}"] if missing else []
        parts += [f"unknown keys: {_listed(unknown)}"] if unknown else []
        raise InputError(
            path, f"not the official NavGPT-2 {'dynamic' if dynamic else 'global'} layout; " + "; ".join(parts)
        )
    shapes = {**want, **{k: _unread_shape(k, cfg.hidden) for k in UNREAD_SHAPES}}
    wrong = [
        f"{k} {list(v.shape)} (expected {list(shapes[k])})" for k, v in state.items() if tuple(v.shape) != shapes[k]
    ]
    if wrong:
        raise InputError(path, f"inconsistent shapes: {_listed(wrong, 4)}")
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in read.items()}, strict=True)
    return model.eval()


def _unread_shape(name: str, hidden: int) -> tuple[int, ...]:
    return tuple(hidden if d == "H" else d for d in UNREAD_SHAPES[name])


def import_official(checkpoint: Path, out: Path, store: Path, heads: int = DEFAULT_HEADS) -> str:
    """Write `out`/best.safetensors + config.json (variant "official", bound to `store`) from an official
    checkpoint; returns a summary paragraph."""
    checkpoint, out = Path(checkpoint), Path(out)
    if heads < 1:
        raise InputError("--heads", f"must be a positive integer, got {heads}")
    check_out_dir(out, MARKER, inputs=[checkpoint, store])
    latents = LatentStore(store)
    state, epoch = read_official(checkpoint)
    model = check_official(checkpoint, state, heads)
    cfg = model.cfg
    if latents.d_model != model.d_llm:
        raise InputError(
            store, f"holds {latents.d_model}-wide latents, the checkpoint {checkpoint} reads {model.d_llm}-wide ones"
        )
    if latents.n_query != cfg.n_query:
        raise InputError(
            store, f"holds {latents.n_query} latents per view, the checkpoint {checkpoint} merges {cfg.n_query}"
        )
    train = TrainConfig(policy=cfg)
    carried = {k: v for k, v in state.items() if k.startswith(OFFICIAL_UNREAD)}
    iteration = (epoch - 1) if epoch else 0  # the official load() returns epoch - 1
    source = {"file": str(checkpoint.resolve()), "sha256": hashlib.sha256(checkpoint.read_bytes()).hexdigest()}
    official = {**source, "epoch": epoch, "heads": heads, "keys": list(state)}

    def write(tmp: Path) -> None:
        save_weights(tmp / BEST, model, train, latents, iteration, carried=carried, official=official)
        write_config(tmp, train, latents)
        atomic_write_json(tmp / MARKER, {**official, "store": str(latents.path), "store_identity": latents.identity})

    replace_dir(out, write, MARKER)
    fusion = "dynamic" if cfg.dynamic_fusion else "global"
    return (
        f"imported {checkpoint} ({len(state)} tensors, epoch {epoch}) -> {out / BEST}: official {fusion} policy, "
        f"hidden {cfg.hidden}, heads {heads} (given, not in the shapes), ffn {cfg.ffn}, {cfg.pano_layers} pano + "
        f"{cfg.graph_layers} graph layers, LLM width {model.d_llm}, bound to store {latents.path} "
        f"({latents.identity})"
    )


def _recreated(name: str, hidden: int) -> Tensor:
    """A never-read key at the official init (BERT normal(0, 0.02) embedding; default Linear / LayerNorm)."""
    g = torch.Generator().manual_seed(0)
    if name.endswith("nav_type_embedding.weight"):
        return torch.randn(2, hidden, generator=g) * 0.02
    if name == "llm.vp_pos_embeddings.0.weight":
        return (torch.rand(768, 14, generator=g) * 2 - 1) / 14**0.5
    if name == "llm.vp_pos_embeddings.0.bias":
        return (torch.rand(768, generator=g) * 2 - 1) / 14**0.5
    return torch.ones(768) if name.endswith("1.weight") else torch.zeros(768)


def official_layout(tensors: Mapping[str, Tensor], cfg_hidden: int, official: dict, iteration: int) -> dict:
    """{'NavGPT': {'epoch', 'state_dict', 'optimizer'}} of our official-variant tensors."""
    ours = {k: v for k, v in tensors.items() if not k.startswith(CARRIED)}
    carried = {k.removeprefix(CARRIED): v for k, v in tensors.items() if k.startswith(CARRIED)}
    state = dict(ours) | {k: carried[k] if k in carried else _recreated(k, cfg_hidden) for k in UNREAD_SHAPES}
    order = [k for k in official.get("keys", []) if k in state]
    order += sorted(k for k in state if k not in order)
    params = {k: nn.Parameter(state[k].clone(), requires_grad=True) for k in order}
    optimizer = torch.optim.AdamW(list(params.values()), lr=1e-5)
    epoch = official.get("epoch") or iteration + 1
    return {"NavGPT": {"epoch": epoch, "state_dict": params, "optimizer": optimizer.state_dict()}}


def export_official(checkpoint: Path, out: Path) -> str:
    """Write our official-variant checkpoint as the official layout to `out` (atomic, never over the input)."""
    checkpoint, out = Path(checkpoint), Path(out)
    if out.resolve() == checkpoint.resolve():
        raise InputError(out, "is the input checkpoint; choose another output file")
    tensors, meta = read_weights(checkpoint)
    pcfg = meta.train.policy
    if pcfg.variant != "official":
        raise InputError(checkpoint, f"is a {pcfg.variant!r} policy; only variant 'official' exports", field="variant")
    layout = official_layout(tensors, pcfg.hidden, meta.official, meta.iteration)
    buf = io.BytesIO()
    torch.save(layout, buf)
    atomic_write_bytes(out, buf.getvalue())
    nav = layout["NavGPT"]
    return f"exported {checkpoint} -> {out}: {len(nav['state_dict'])} tensors, epoch {nav['epoch']}"


__all__ = ["DEFAULT_HEADS", "export_official", "import_official", "read_official"]
