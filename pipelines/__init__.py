"""dcorr.pipelines: orchestration only (presets, build, the Typer CLI)."""
