"""`navgpt2 visualize`: top-down pictures of predicted trajectories and a static HTML gallery to browse them."""
