"""Demonstration data: robomimic-layout hdf5 files (``hdf5``), the sequence dataset
(``dataset``) and demo generation with the scripted experts (``generate``)."""
