# The web console.
host: 127.0.0.1         # loopback by default; any other address needs the operator token
port: 8080
data_root: null         # logs and maps may only be opened below this folder
token_env: BEVPF_TOKEN
private: false
max_map_views: 32       # map views (viser websockets) at once; the next is closed with 1013 (docs/console_security.md)
max_stream_clients: 64  # state-stream websockets (/api/stream) at once; the next is closed with 1013
journal_max_mb: 64      # past this, journal.jsonl is compacted to what a resume needs; the full one kept as journal.<n>.jsonl
journal_keep: 8         # compacted-away journals kept (the oldest deleted first); 0: none
