defaults:
  - render_schema
  - _self_
method: maxmip
compile: auto
