# Adam with early stopping on validation; every value is listed by `tailq train --cfg job`.
