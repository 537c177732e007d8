# The run's log file <run dir>/<tool>.log (train.log, evaluate.log, ...): every line the tool printed
# (rockrl.util.console.say) and library warnings; the console shows the same lines, without timestamps.
version: 1
formatters:
  simple:
    format: '[%(asctime)s] %(message)s'
handlers:
  file:
    class: logging.FileHandler
    formatter: simple
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [file]
disable_existing_loggers: false
