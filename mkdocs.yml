site_name: PTL - Progressive Transfer Learning for dexterous in-hand manipulation
site_description: Gymnasium hand tasks and model-based agents with the stable-baselines3 interface
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Environments:
      - Baoding balls: baoding.md
      - Cube reorientation: cube.md
      - The hand scene: scene.md
      - Reference scores: reference_scores.md
  - Agents:
      - The agent (PTLAgent): agent.md
      - Progressive transfer: transfer.md
  - The ptl command: cli.md
  - Running on a cluster: cluster.md
  - Results:
      - Headline results: results.md
      - Experiments:
          - Learning levers: experiments/learning-levers.md
          - Planner settings: experiments/planner-settings.md
          - Model probes: experiments/model-probes.md
          - Oracle: experiments/oracle.md
          - Compute: experiments/compute.md
          - Cube: experiments/cube.md
          - Float32 levers: experiments/float32-levers.md
          - Action noise: experiments/action-noise.md
          - Drops: experiments/drops.md
          - Reaching the bar: experiments/reaching-the-bar.md
          - Transfer: experiments/transfer.md
