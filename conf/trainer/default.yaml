# Lightning Trainer for the EM fit (one epoch = one EM iteration).
accelerator: cpu
devices: 1
strategy: auto
batch_size: 64              # demonstrations per E-step batch
threads: 1                  # torch threads (small tensor work is fastest single-threaded here)
progress_bar: true
