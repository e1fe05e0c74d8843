"""The application: workspace + duckdb store, the stage pipeline, exports, evaluation, the CLI."""
