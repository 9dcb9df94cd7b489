"""The studies' readings (``bench.studies.study``), one module per study (``p_criterion``, ``departure``,
``z_and_xi``, ``emg``, ``knee``) and what they share (``common``): every number in a ``reading.md`` computed
from the study's results store, nothing typed in.  They read the store and the summary through
``bench.harness`` and draw with ``bench.plots``; nothing in ``bench.harness`` imports them."""
