"""``python -m tests.models.train_synthetic --out DIR <models.train args>``: the training CLI on synthetic data.

Used by the DDP test under ``torchrun``; each rank also writes a digest of its final weights to
``OUT/rank<R>.sha`` so the test can check that the ranks stayed in sync."""
import hashlib
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from models.train import main  # noqa: E402
from tests.models.synthetic import synthetic_embed, synthetic_training_data  # noqa: E402


def weights_digest(state_dict) -> str:
    digest = hashlib.sha256()
    for name, tensor in sorted(state_dict.items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().numpy().tobytes())
    return digest.hexdigest()


if __name__ == "__main__":
    argv = sys.argv[1:]
    state = main(argv, data=synthetic_training_data(), embed=synthetic_embed)
    out = Path(argv[argv.index("--out") + 1])
    (out / f"rank{os.environ.get('RANK', '0')}.sha").write_text(weights_digest(state["denoiser_train"]))
