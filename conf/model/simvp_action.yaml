# SimVP given the action: the window's actions scale and shift every gSTA block's input (FiLM). No
# reference conditions SimVP on an action; this is the project's design. Everything else is model/simvp.yaml.
defaults:
  - simvp
  - _self_

action: film
