"""What a run leaves behind: the run table and summary (``result``), the run folder (``run_folder``),
the figures (``plots``) and a table rebuilt from .tlogs (``tlog_result``).
"""
