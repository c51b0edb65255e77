"""DataLoader workers must not deadlock when the parent used OpenCV's thread pool first."""

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import cv2, numpy as np, torch
    from geosem.data.build import make_loader

    img = np.random.rand(1024, 1024, 3).astype(np.float32)
    cv2.GaussianBlur(img, (0, 0), 2.0)  # the parent creates OpenCV's thread pool

    class Images(torch.utils.data.Dataset):
        def __len__(self):
            return 4

        def __getitem__(self, i):
            small = cv2.resize(img, (64, 64), interpolation=cv2.INTER_AREA)
            return {"x": torch.from_numpy(small), "sample_id": str(i)}

    n = sum(b["x"].shape[0] for b in make_loader(Images(), batch_size=2, shuffle=False, num_workers=1))
    print("loaded", n)
""")


def test_workers_after_parent_opencv_pool_do_not_hang():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "loaded 4" in out.stdout
