# Validate every pushed batch of episodes; fail the pipeline on errors and show the findings
# as a JUnit test report in the merge request. Copy into .gitlab-ci.yml of the data repository.
variables:
  BATCH: batches/new
  CONTRACT: contracts/tabletop-pick-place.yaml
  DATASET: datasets/current

validate-batch:
  image: python:3.11-slim
  rules:
    - changes: ["batches/**/*"]
  before_script:
    - pip install democli
  script:
    - democli validate "$BATCH" --contract "$CONTRACT" --report-format junit --report-file democli.xml --fail-on none
    - democli validate "$BATCH" --contract "$CONTRACT" --fail-on error
    - if [ -f "$DATASET/dataset.json" ]; then democli dedup "$BATCH" --against "$DATASET" --fail-on warning; fi
  artifacts:
    when: always
    reports:
      junit: democli.xml
