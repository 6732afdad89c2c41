# Fault scenario: 30 % of the acquisition buffers are lost (independent Bernoulli drops) on
# their way to the localizer. Everything else is the nominal run (the defaults). The dropped
# buffers are never put on the wire, so in lockstep nobody waits for them; the localizer just
# has fewer fixes, and the controller holds its last command in between (docs/faults.md).
name: faults_drop
description: Nominal run with 30 % Bernoulli loss of acquisition buffers
duration_s: 100.0
seed: 1
faults:
  topics:
    buffer:            # topic name, or its key suffix acq/buffer
      drop_p: 0.3
