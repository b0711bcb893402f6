"""The raw formats, one module per format, each a reader to the canonical dataset
(docs/data.md): highD and AD4CHE (sharing the highD layout of ``levelx``), NGSIM, SUMO FCD.
``dlirl.data.readers`` dispatches on the format's name."""
