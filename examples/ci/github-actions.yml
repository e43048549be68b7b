# Validate every pushed batch of episodes; fail the job on errors, annotate the findings.
# Copy to .github/workflows/validate-batch.yml in the repository that holds your data
# (or its DVC/git-annex pointers), and set BATCH and CONTRACT below.
name: validate-batch
on:
  push:
    paths: ["batches/**"]
  pull_request:
    paths: ["batches/**"]

env:
  BATCH: batches/new            # the folder of new episodes this push adds
  CONTRACT: contracts/tabletop-pick-place.yaml
  DATASET: datasets/current     # the version the batch will join (for duplicates)

jobs:
  validate:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
        with:
          lfs: true
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Install democli
        run: pip install democli
      - name: Validate the batch (annotations on the run)
        run: democli validate "$BATCH" --contract "$CONTRACT" --report-format github --fail-on error
      - name: Look for duplicates of episodes already in the dataset
        if: hashFiles(format('{0}/dataset.json', env.DATASET)) != ''
        run: democli dedup "$BATCH" --against "$DATASET" --report-format github --fail-on warning
      - name: JUnit report for the test tab
        if: always()
        run: democli validate "$BATCH" --contract "$CONTRACT" --report-format junit --report-file democli.xml --fail-on none
      - uses: actions/upload-artifact@v4
        if: always()
        with:
          name: democli-report
          path: democli.xml
