"""The chain closes: render -> true field -> voting -> PnP gives back the pose (ADD < 2e-5 of the diameter)."""
import cv2
import numpy as np
import pytest
import torch
from gen_fixture import OBJECTS, small_config

from datagen.bop import format as bop
from datagen.run.generate import generate
from datagen.targets import vector_field
from innovcnn.metrics import add
from innovcnn.pnp import solve_pnp
from innovcnn.voting import ransac_voting

pytestmark = pytest.mark.gl


def test_render_field_vote_pnp_recovers_pose(tmp_path):
    cfg = small_config(tmp_path, rendered=20, test=0, objects=OBJECTS,
                       generate={"scene_size": 20, "shard_size": 10})
    generate(cfg, out=tmp_path / "d", progress=False)
    root = tmp_path / "d"
    info = bop.load_models_info(root / "models" / "models_info.json")
    kp3 = bop.load_keypoints(root / "keypoints.json")
    from datagen.models.mesh import load_mesh
    worst = {}
    for oid in (1, 2, 3):
        pts = load_mesh(root / "models" / f"obj_{oid:06d}.ply", units="mm").vertices
        recs = [r for r in bop.load_split(root / "train_render") if r.instances[0].obj_id == oid]
        assert len(recs) == 20
        masks = np.stack([cv2.imread(str(r.instances[0].mask_visib), cv2.IMREAD_GRAYSCALE) > 0 for r in recs])
        fields = np.stack([vector_field(m, r.instances[0].kpts_2d) for m, r in zip(masks, recs)])
        kp, cov = ransac_voting(torch.from_numpy(masks), torch.from_numpy(fields), seed=0)
        errs = []
        for b, r in enumerate(recs):
            R, t = solve_pnp(kp3[oid], kp[b].double().numpy(), r.K, cov=cov[b].double().numpy())
            errs.append(add(R, t, r.instances[0].R_m2c, r.instances[0].t_m2c, pts))
        worst[oid] = max(errs) / info[oid]["diameter"]
    # measured: at most 1.8e-6 of the diameter (float32 voting); allowed 2e-5, a 10x margin. Keypoint labels
    # half a pixel off cost 0.7 to 1.0 % of d, which the old bound (1 % of d) let through for two objects.
    assert all(v < 2e-5 for v in worst.values()), worst
