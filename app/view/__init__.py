"""The mission view: a timeline of what the collector hears, a live web page, its replay, and an MCAP log.

- `timeline`: what the collector (`bjot up`, `bjot collect`) hears over Zenoh, as timed JSON records
  (RUN_DIR/timeline.jsonl), and the append-only log the page reads;
- `server`: the page (static files in `static/`) and its data over HTTP and server-sent events (starlette, uvicorn);
- `mcap_log`: the timeline as RUN_DIR/mission.mcap (JSON-schema channels and Foxglove's well-known schemas).

The view only listens: no role sends anything for it (docs/view.md).
"""

__all__ = ["DEFAULT_PORT"]

#: The page's port when none is asked for (a free one when another program has it). Here, not in `server`, so
#: that the CLI names it without importing the server: every role process imports the CLI, none serves a page.
DEFAULT_PORT = 8765
