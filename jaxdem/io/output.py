"""An output folder: HDF5 snapshots, ParaView frames and a time-series index.

Layout of ``DIR``::

    snap_00001000.h5   full simulation state (resumable, see jaxdem.resume)
    frame_00001000.vtp ParaView points with radius, velocity, spin, body id
    particles.pvd      ParaView collection of all frames (open this one)

A folder that already holds output is never overwritten silently: pass
``overwrite=True`` or resume from it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._errors import OutputError
from . import files as _io
from .checkpoint import load_simulation, save_simulation

__all__ = ["Output", "resume"]


class Output:
    """Writes what a run produces into one folder (``writer=`` of :func:`jaxdem.run`).

    Args:
        directory: the output folder; created if needed.
        overwrite: replace an existing jaxdem output folder.
        vtk: also write ParaView frames.
        attrs: extra metadata (JSON-serialisable) stored in every snapshot,
            e.g. the scenario's settings.
        resume: continue an existing folder (its files are kept).
        fields: extra per-particle arrays for the ParaView frames (name ->
            ``(N,)``), e.g. each particle's grain shape.
    """

    def __init__(
        self, directory, *, overwrite=False, vtk=True, attrs=None, resume=False, fields=None
    ):
        self.directory = Path(directory)
        if resume:
            if not self.directory.is_dir():
                raise FileNotFoundError(f"cannot resume: {self.directory} does not exist.")
            # A run killed while writing leaves its temp file: ours, so it goes.
            _io.remove_stale_temporaries(self.directory)
        else:
            _io.prepare_output_dir(self.directory, overwrite=overwrite)
        self.vtk = vtk
        self.attrs = dict(attrs or {})
        self.fields = {k: np.asarray(v) for k, v in (fields or {}).items()}
        self._frames = self._existing_frames() if resume else []

    def _existing_frames(self):
        frames = []
        for f in sorted(self.directory.glob("frame_*.vtp")):
            step = int(f.stem.split("_")[1])
            snap = self.directory / f"snap_{step:08d}.h5"
            time = float(_io.read_snapshot(snap)[1]["jaxdem"]["time"]) if snap.exists() else 0.0
            frames.append((time, f.name))
        return frames

    def write(self, sim) -> Path:
        """Write the snapshot (and frame) for the simulation's current step.

        Raises :class:`jaxdem.OutputError` if the disk is full or the folder is
        not writable; every file written before stays intact (the writes are
        atomic) and the run can be resumed from the latest snapshot.
        """
        try:
            return self._write(sim)
        except OSError as err:
            latest = self.latest()
            raise OutputError(
                f"writing step {int(sim.state.step_count)} to {self.directory} failed: {err}. "
                f"Nothing written before is lost; the latest complete snapshot is {latest}. "
                f"Free space (or fix the folder's permissions) and continue with "
                f"--resume {self.directory} (jaxdem.resume)."
            ) from err

    def _write(self, sim) -> Path:
        st = sim.state
        step = int(st.step_count)
        if self.vtk:
            name = f"frame_{step:08d}.vtp"
            _io.write_vtp(
                self.directory / name,
                np.asarray(st.pos),
                {
                    "radius": np.asarray(st.radius),
                    "velocity": np.asarray(st.vel),
                    "spin": np.asarray(st.spin),
                    "body": np.asarray(st.body),
                    "mass": np.asarray(st.mass),
                    **self.fields,
                },
            )
            self._frames = [f for f in self._frames if f[1] != name]
            self._frames.append((float(st.time), name))
            _io.write_pvd(self.directory / "particles.pvd", self._frames)
        # The snapshot goes last: it is what resume trusts.
        return save_simulation(self.directory / f"snap_{step:08d}.h5", sim, self.attrs)

    def latest(self):
        return _io.latest_snapshot(self.directory)


def resume(directory):
    """``(sim, attrs)`` from the latest snapshot in ``directory``."""
    snap = _io.latest_snapshot(directory)
    if snap is None:
        raise FileNotFoundError(f"no snapshot (snap_*.h5) in {directory}: nothing to resume from.")
    return load_simulation(snap)
