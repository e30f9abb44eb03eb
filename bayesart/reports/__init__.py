"""Reports: Markdown and figures rendered from the workflows' results (one table writer)."""
