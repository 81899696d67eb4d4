"""Extraction throughput: the tiny backbone on this CPU (fp32 vs bf16), analytic FLOPs of the real presets and the
GPU time they imply for all R2R candidate views, and (`--device cuda`) a measured real-width run.

    python benchmarks/bench_extract.py                  # CPU: tiny, fp32 and bf16
    python benchmarks/bench_extract.py --data-dir demo  # + a full `navgpt2 extract` of val_unseen on the demo world
    python benchmarks/bench_extract.py --device cuda    # real-width random ViT-g + Q-former + FlanT5-XL, bf16
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.vlm.flops import LLMS, view_flops  # noqa: E402

R2R_DISTINCT_VIEWS = 38_794  # distinct candidate views of the 90 MP3D scans (42,936 candidates share them)
GPU_PEAK_TFLOPS = {"A100 bf16 dense": 312.0, "H100 SXM bf16 dense": 989.0}
MFU = 0.4  # assumed model-FLOP utilisation for the implied times (inference at batch 64, no tuning)
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def _timed(fn, repeat: int) -> float:
    fn()  # warm-up (allocations, oneDNN kernels)
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def bench_tiny(batch: int, repeat: int) -> dict:
    from pipeline.vlm.backbone import FrozenVLM
    from pipeline.vlm.presets import resolve_backbone

    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (168, 224, 3), dtype=np.uint8) for _ in range(batch)]
    texts = _instructions(batch)
    out = {}
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        vlm = FrozenVLM.load(resolve_backbone("tiny"), dtype=dtype)
        px = vlm.preprocess(images)
        t_pre = _timed(lambda vlm=vlm: vlm.preprocess(images), repeat)
        t_view = _timed(lambda vlm=vlm, px=px: vlm.view_latents(px), repeat)
        t_instr = _timed(lambda vlm=vlm: vlm.instruction_latents(texts), repeat)
        out[name] = {
            "views_per_s": batch / (t_view + t_pre),
            "views_per_s_model_only": batch / t_view,
            "instructions_per_s": batch / t_instr,
        }
    return out


def _instructions(n: int) -> list[str]:
    path = SHARED / "R2R" / "annotations" / "R2R_val_unseen.json"
    if path.is_file():
        return [ep["instructions"][0] for ep in json.loads(path.read_text())[:n]]
    return ["Walk past the sofa, turn left into the kitchen and stop next to the fridge."] * n


def bench_extract_command(data_dir: Path, split: str) -> dict:
    from pipeline.store.extract import ExtractConfig, run_extract

    tmp = Path(tempfile.mkdtemp())
    try:
        s = run_extract(ExtractConfig(split=split, data_dir=data_dir, store=tmp / "s.zarr"))
        return {
            "split": split,
            "views": s.new_views,
            "instructions": s.new_instructions,
            "seconds": s.seconds,
            "views_per_s": s.new_views / s.seconds,
            "bytes": s.store_bytes,
            "bytes_per_view": s.store_bytes / max(s.new_views, 1),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def analytic() -> dict:
    rows = {}
    for preset in LLMS:
        f = view_flops(preset)
        total = f["total"] * R2R_DISTINCT_VIEWS
        rows[preset] = {
            "gflops_per_view": {k: v / 1e9 for k, v in f.items()},
            "pflops_all_r2r_views": total / 1e15,
            "implied_gpu_minutes": {gpu: total / (peak * 1e12 * MFU) / 60 for gpu, peak in GPU_PEAK_TFLOPS.items()},
        }
    return rows


def bench_cuda(n_views: int, batch: int) -> dict:
    """Real-width random layers (ViT-g/14 39 layers, Q-former, FlanT5-XL encoder), bf16, on the GPU."""
    from transformers import (
        InstructBlipConfig,
        InstructBlipForConditionalGeneration,
        InstructBlipQFormerConfig,
        InstructBlipVisionConfig,
        T5Config,
    )

    vision = InstructBlipVisionConfig(
        hidden_size=1408,
        intermediate_size=6144,
        num_hidden_layers=39,
        num_attention_heads=16,
        image_size=224,
        patch_size=14,
    )
    qformer = InstructBlipQFormerConfig(encoder_hidden_size=1408)
    text = T5Config(
        d_model=2048,
        d_kv=64,
        d_ff=5120,
        num_layers=24,
        num_decoder_layers=1,
        num_heads=32,
        feed_forward_proj="gated-gelu",
        vocab_size=32128,
    )
    cfg = InstructBlipConfig(
        vision_config=vision.to_dict(),
        qformer_config=qformer.to_dict(),
        text_config=text.to_dict(),
        num_query_tokens=32,
    )
    torch.set_default_dtype(torch.bfloat16)
    with torch.device("cuda"):
        model = InstructBlipForConditionalGeneration(cfg).eval()
    torch.set_default_dtype(torch.float32)
    enc = model.language_model.get_encoder()
    px = torch.randn(batch, 3, 224, 224, device="cuda", dtype=torch.bfloat16)
    q_ids = torch.randint(0, 1000, (batch, 16), device="cuda")
    pre = torch.randn(batch, 8, 2048, device="cuda", dtype=torch.bfloat16)  # prompt tokens around the 32 images

    @torch.inference_mode()
    def step() -> None:
        img = model.vision_model(pixel_values=px).last_hidden_state
        q = model.qformer(
            input_ids=q_ids,
            attention_mask=torch.ones(batch, 48, device="cuda", dtype=torch.long),
            query_embeds=model.query_tokens.expand(batch, -1, -1),
            encoder_hidden_states=img,
            encoder_attention_mask=torch.ones(img.shape[:2], device="cuda", dtype=torch.long),
        )
        tokens = model.language_projection(q.last_hidden_state[:, :32])
        enc(inputs_embeds=torch.cat([pre, tokens], 1)).last_hidden_state.float().sum().item()

    step()
    torch.cuda.synchronize()
    steps = max(1, n_views // batch)
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    torch.cuda.synchronize()
    dt = time.perf_counter() - t0
    vps = steps * batch / dt
    flops = view_flops("flant5-xl")["total"]
    return {
        "device": torch.cuda.get_device_name(),
        "views": steps * batch,
        "views_per_s": vps,
        "achieved_tflops": vps * flops / 1e12,
        "all_r2r_views_minutes": R2R_DISTINCT_VIEWS / vps / 60,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--views", type=int, default=384, help="views to time in --device cuda mode")
    ap.add_argument("--data-dir", type=Path, help="also time a full `navgpt2 extract` on this data dir")
    ap.add_argument("--split", default="val_unseen")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    result: dict = {"analytic": analytic()}
    if args.device == "cuda":
        result["cuda_flant5_xl_width"] = bench_cuda(args.views, args.batch)
    else:
        result["tiny_cpu"] = bench_tiny(args.batch, args.repeat)
        if args.data_dir:
            result["extract_command"] = bench_extract_command(args.data_dir, args.split)
    for preset, row in result["analytic"].items():
        g = row["gflops_per_view"]
        gpu = ", ".join(f"{k}: {v:.1f} min" for k, v in row["implied_gpu_minutes"].items())
        print(
            f"{preset:11s} {g['vit']:.0f} (ViT) + {g['qformer']:.0f} (Q-former) + {g['llm']:.0f} (LLM) = "
            f"{g['total']:.0f} GFLOPs/view; {R2R_DISTINCT_VIEWS} views = {row['pflops_all_r2r_views']:.1f} PFLOPs "
            f"-> {gpu} at {MFU:.0%} MFU"
        )
    if "tiny_cpu" in result:
        t = result["tiny_cpu"]
        for name in ("fp32", "bf16"):
            r = t[name]
            print(
                f"tiny {name}: {r['views_per_s']:.0f} views/s ({r['views_per_s_model_only']:.0f} model only), "
                f"{r['instructions_per_s']:.0f} instructions/s"
            )
        print(
            f"bf16/fp32: views x{t['bf16']['views_per_s'] / t['fp32']['views_per_s']:.2f}, "
            f"instructions x{t['bf16']['instructions_per_s'] / t['fp32']['instructions_per_s']:.2f}"
        )
    if "extract_command" in result:
        e = result["extract_command"]
        print(
            f"navgpt2 extract {e['split']}: {e['views']} views + {e['instructions']} instructions in "
            f"{e['seconds']:.1f} s ({e['views_per_s']:.0f} views/s end to end), {e['bytes'] / 1e6:.1f} MB, "
            f"{e['bytes_per_view']:.0f} B/view on disk"
        )
    if "cuda_flant5_xl_width" in result:
        c = result["cuda_flant5_xl_width"]
        print(
            f"{c['device']}: {c['views_per_s']:.1f} views/s at FlanT5-XL width, {c['achieved_tflops']:.0f} TFLOP/s "
            f"achieved; all R2R views in {c['all_r2r_views_minutes']:.1f} min"
        )
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
