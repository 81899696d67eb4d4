"""The frozen InstructBLIP of NavGPT-2; the only package of the project that imports `transformers`."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # set before any submodule imports huggingface_hub: loading stays offline
