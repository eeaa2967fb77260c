"""``python -m inaf_batch.weights``: rewrite digests.json from the shipped checkpoints (after training them)."""

import json

from inaf_batch.weights import DIGESTS_FILE, computed_digests

DIGESTS_FILE.write_text(json.dumps(computed_digests(), indent=2, sort_keys=True) + "\n")
print(f"wrote {DIGESTS_FILE.name}")
