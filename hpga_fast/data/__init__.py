"""Demonstration data: robomimic-layout hdf5 files (``hdf5``), the sequence dataset
(``dataset``), demo generation (``generate``: scripted or teleoperator-style experts, or
MimicGen-style re-targeting from ``mimicgen``), published robomimic / MimicGen files
(``published``: their env names and layouts; ``convert``: delta actions to absolute) and file
statistics (``stats``)."""
