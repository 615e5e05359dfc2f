from tools.cli import run_process

run_process()
