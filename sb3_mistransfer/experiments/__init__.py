"""
The paper's experiments: named scenarios, a resumable multi-seed runner (process pool or Ray), figures and the
tables of the results page (``python -m sb3_mistransfer.experiments list|run|plot|report``, see :mod:`.cli`).

- :mod:`.scenarios`: every experiment of Section 6 / Appendix D as data (variants, sources, panels, controls);
- :mod:`.sources`: source-dataset recipes, cached on disk per (recipe, seed);
- :mod:`.runs`: one (variant, seed) run turned into the rows of its CSV; :mod:`.recording`: the callbacks;
- :mod:`.runner`: planning, resuming and the process / Ray backends; :mod:`.results`: the files and statistics;
- :mod:`.plots`, :mod:`.report`: figures and markdown tables;
- :mod:`.lqg`, :mod:`.lqg_transfer`, :mod:`.sample_efficiency`: the main job and the earlier LQG runners.
"""
