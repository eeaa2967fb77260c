"""The engine: what plans a pipeline (``dag``), keys and stores its entries (``cache``,
``code_digest``), reads its settings (``config``) and data contracts (``schemas``), streams rows
between stages computed together (``streaming_handoff``), and reads cached tables back as arrays
(``tables``, ``readers``). It knows no stage by name: they come to it as a registry
(``inaf_batch.stages.STAGES``)."""
