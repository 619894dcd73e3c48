# Hydra's default job logging (console and <run dir>/train.log), with the log file opened at the
# first record instead of at start-up: a run refused before it logs anything creates no file, and
# the refusal itself is not written into the train.log of a run already in that directory.
version: 1
formatters:
  simple:
    format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stdout
  file:
    class: logging.FileHandler
    formatter: simple
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    delay: true
root:
  level: INFO
  handlers: [console, file]
disable_existing_loggers: false
