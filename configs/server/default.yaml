# The web console.
host: 127.0.0.1         # loopback by default; any other address needs the operator token
port: 8080
data_root: null         # logs and maps may only be opened below this folder
token_env: BEVPF_TOKEN
private: false
