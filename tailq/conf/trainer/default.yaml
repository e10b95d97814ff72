# Adam, one-cycle schedule (warm-up, cosine decay) over trainer.epochs, early stopping on
# validation; trainer.schedule=plateau for the decay-on-plateau schedule. Every value is listed by
# `tailq train --cfg job`.
