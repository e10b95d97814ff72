# Longitudinal: action a_lon from (dhw, thw, ttc_inv, v_ego, v_lead).
name: 1d
