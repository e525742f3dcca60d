# python serve.py policy=PATH [port=8000] [host=127.0.0.1] [api_key=KEY]
#   policy: an exported policy folder (a run dir's export/) or a Lightning .ckpt
policy: ???
host: 127.0.0.1         # localhost only; host=0.0.0.0 to serve other machines (then set api_key)
port: 8000
api_key: null           # set: clients must send 'Authorization: Api-Key <key>'
max_message_bytes: 8388608   # larger requests get an error reply (4x this closes the connection)
device: cpu

hydra:
  run:
    dir: outputs/serve/${now:%Y-%m-%d}_${now:%H-%M-%S}
  job:
    chdir: false
