# A sim-to-real report in a user's CI (GitHub Actions): build simgap, run a gated
# experiment on your scene and photos, keep the report, and fail when a headline figure
# falls against the main branch's metrics.json by more than a stated tolerance.
#
# Copy to .github/workflows/simgap.yml in your repository and set:
#   SIMGAP_REF        the simgap revision to build (a tag or commit);
#   EXPERIMENT        your experiment file (its [render] scene and [real] data point at your
#                     scene file and photos; its [gates] fail the run on their own);
#   TOLERANCE         the largest fall of a headline figure accepted against main (0.05).
# The runner needs no GPU: simgap renders on Mesa's lavapipe and trains on the CPU.
name: simgap
on:
  push:
    branches: [main]
  pull_request:
env:
  SIMGAP_REF: main
  EXPERIMENT: experiments/my-site.toml
  TOLERANCE: "0.05"
jobs:
  sim-to-real:
    runs-on: ubuntu-24.04
    timeout-minutes: 90
    steps:
      - uses: actions/checkout@v4
      - name: Build simgap (cached by revision)
        uses: actions/cache@v4
        with:
          path: simgap
          key: simgap-${{ env.SIMGAP_REF }}
      - run: |
          if [ ! -x simgap/target/release/simgap ]; then
            git clone https://example.invalid/simgap.git simgap   # your simgap mirror
            git -C simgap checkout "$SIMGAP_REF"
            (cd simgap && ./simgap.sh weights && cargo build --release)
          fi
          sudo apt-get install -y -q mesa-vulkan-drivers libvulkan1
      - name: Run the experiment (its [gates] fail the job)
        run: XDG_RUNTIME_DIR=/tmp simgap/target/release/simgap workbench "$EXPERIMENT" --out out/report
      - name: Keep the report
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: simgap-report
          path: |
            out/report/report.html
            out/report/report.md
            out/report/metrics.json
      - name: Main branch's figures
        if: github.event_name == 'pull_request'
        uses: dawidd6/action-download-artifact@v6
        with:
          branch: main
          name: simgap-report
          path: main-report
        continue-on-error: true
      - name: Compare against main (fails on a fall larger than TOLERANCE)
        if: github.event_name == 'pull_request' && hashFiles('main-report/metrics.json') != ''
        run: simgap/target/release/simgap report --compare main-report/metrics.json out/report/metrics.json --fail-on-drop "$TOLERANCE" | tee -a "$GITHUB_STEP_SUMMARY"
