"""The shipped checkpoints' digests file, which keys the learned stages without loading torch."""

import json

import pytest

from inaf_batch.engine.config import load_pipeline
from inaf_batch.errors import ConfigError
from inaf_batch.stages import dl_pe, fusion
from inaf_batch.weights import DIGESTS_FILE, WEIGHTS_DIR, computed_digests, shipped_digests


def test_the_digests_file_holds_what_the_shipped_checkpoints_are():
    """Stale digests would key a run's learned stages by weights it does not run: after training
    new ones, `python -m inaf_batch.weights` rewrites the file."""
    assert json.loads(DIGESTS_FILE.read_text()) == computed_digests()


def test_shipped_weights_are_keyed_as_loading_them_keys_them(tmp_path, monkeypatch):
    """The same keys from the file as from the loaded checkpoint, for a shipped name and for a
    copy of its bytes elsewhere; an unknown file is loaded (and refused when it is no checkpoint)."""
    inaf = load_pipeline("inaf")
    dl_config = dl_pe.DlPeConfig(**inaf.sections.get("dl_pe", {}))
    fusion_config = fusion.FusionConfig(**inaf.sections.get("fusion", {}))
    from_file = (dl_pe.encoder_key(dl_config), fusion.weights_key(fusion_config))
    copy = tmp_path / "copy.pt"
    copy.write_bytes((WEIGHTS_DIR / f"{fusion_config.weights}.pt").read_bytes())
    assert shipped_digests(copy) is not None and fusion.weights_key(fusion.FusionConfig(weights=str(copy))) == from_file[1]
    for digests in (None, {}):  # the shipped file's, then none, as for a checkpoint of one's own
        if digests is not None:
            monkeypatch.setattr("inaf_batch.weights._digests", lambda: digests)
        assert (dl_pe.encoder_key(dl_config), fusion.weights_key(fusion_config)) == from_file
        with pytest.raises(ConfigError, match="no DL-PE range-image encoder"):
            dl_pe.encoder_key(dl_pe.DlPeConfig(weights="icp_qe"))
