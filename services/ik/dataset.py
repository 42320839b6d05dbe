"""IK training data: joints sampled uniformly within the limits, FK gives the tip positions.

A dataset file is a numpy ``.npz`` with ``joints`` (N, n) [rad or m], ``positions`` (N, 3) [m],
``joint_names``, ``tip_link``, ``robot_name`` and ``urdf_sha256`` (the dataset is bound to the exact
URDF it was made from).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colonypick.services.ik.kinematics import Kinematics, KinematicsError

log = logging.getLogger(__name__)


@dataclass
class IKDataset:
    """Joint/position pairs of one robot chain.

    Attributes:
        joints: chain joints, shape (N, n).
        positions: tip positions in the base frame [m], shape (N, 3).
        joint_names: the n chain joint names.
        tip_link, robot_name, urdf_sha256: what the pairs belong to.
    """

    joints: np.ndarray
    positions: np.ndarray
    joint_names: list[str]
    tip_link: str
    robot_name: str
    urdf_sha256: str

    def __len__(self) -> int:
        return int(self.joints.shape[0])

    def save(self, path: str | Path) -> Path:
        """Write the dataset as ``.npz`` (the suffix is added when missing)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_suffix(path.suffix + ".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path,
            joints=self.joints,
            positions=self.positions,
            joint_names=np.array(self.joint_names),
            tip_link=np.array(self.tip_link),
            robot_name=np.array(self.robot_name),
            urdf_sha256=np.array(self.urdf_sha256),
        )
        return path

    @classmethod
    def load(cls, path: str | Path) -> IKDataset:
        """Read a dataset written by :meth:`save`."""
        try:
            with np.load(Path(path), allow_pickle=False) as z:
                return cls(
                    joints=z["joints"].astype(float),
                    positions=z["positions"].astype(float),
                    joint_names=[str(x) for x in z["joint_names"]],
                    tip_link=str(z["tip_link"]),
                    robot_name=str(z["robot_name"]),
                    urdf_sha256=str(z["urdf_sha256"]),
                )
        except (OSError, KeyError, ValueError) as exc:
            raise KinematicsError(f"cannot read the IK dataset {path}: {exc}") from exc

    def check_matches(self, kin: Kinematics) -> None:
        """Raise :class:`KinematicsError` unless made from ``kin``'s URDF and tip link."""
        if self.urdf_sha256 != kin.urdf_sha256 or self.tip_link != kin.tip_link:
            raise KinematicsError(
                "the dataset was made from another URDF or tip link "
                f"({self.robot_name}/{self.tip_link}, sha256 {self.urdf_sha256[:12]})"
            )


def make_dataset(
    kin: Kinematics, n: int = 10_000, seed: int = 0, device: str = "cpu"
) -> IKDataset:
    """Sample ``n`` chain configurations uniformly within the limits and their tip positions.

    FK runs batched through pytorch-kinematics on ``device`` ("cpu" or "cuda").
    """
    import torch

    if n <= 0:
        raise KinematicsError("the dataset needs at least one sample")
    rng = np.random.default_rng(seed)
    q = kin.sample(n, rng)
    with torch.no_grad():
        pos = kin.fk_torch(torch.as_tensor(q, dtype=torch.float64, device=device)).cpu().numpy()
    log.info("dataset: %d samples of %s/%s", n, kin.robot_name, kin.tip_link)
    return IKDataset(
        joints=q,
        positions=pos,
        joint_names=list(kin.chain_names),
        tip_link=kin.tip_link,
        robot_name=kin.robot_name,
        urdf_sha256=kin.urdf_sha256,
    )
