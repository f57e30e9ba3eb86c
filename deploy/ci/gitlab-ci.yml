# A sim-to-real report in a user's CI (GitLab CI): build simgap, run a gated experiment on
# your scene and photos, keep the report as an artifact, and fail a merge request when a
# headline figure falls against the main branch's metrics.json by more than TOLERANCE.
#
# Copy into your .gitlab-ci.yml and set the variables below (EXPERIMENT's [render] scene
# and [real] data point at your scene file and photos; its [gates] fail the job on their
# own). The runner needs no GPU: simgap renders on Mesa's lavapipe and trains on the CPU.
variables:
  SIMGAP_REF: main
  EXPERIMENT: experiments/my-site.toml
  TOLERANCE: "0.05"

sim-to-real:
  image: rust:1-bookworm
  timeout: 90m
  cache:
    key: simgap-$SIMGAP_REF
    paths: [simgap/]
  script:
    - apt-get update -q && apt-get install -y -q mesa-vulkan-drivers libvulkan1 python3-pip
    - |
      if [ ! -x simgap/target/release/simgap ]; then
        git clone https://example.invalid/simgap.git simgap   # your simgap mirror
        git -C simgap checkout "$SIMGAP_REF"
        (cd simgap && ./simgap.sh weights && cargo build --release)
      fi
    - XDG_RUNTIME_DIR=/tmp simgap/target/release/simgap workbench "$EXPERIMENT" --out out/report
    - |
      if [ -n "$CI_MERGE_REQUEST_IID" ]; then
        # The main branch's last report (this job's artifact on main).
        curl -sfL --header "JOB-TOKEN: $CI_JOB_TOKEN" -o main.zip \
          "$CI_API_V4_URL/projects/$CI_PROJECT_ID/jobs/artifacts/main/download?job=sim-to-real" &&
          unzip -q -o main.zip -d main-report || echo "no report on main yet: nothing to compare"
        if [ -f main-report/out/report/metrics.json ]; then
          simgap/target/release/simgap report --compare main-report/out/report/metrics.json out/report/metrics.json --fail-on-drop "$TOLERANCE"
        fi
      fi
  artifacts:
    when: always
    paths:
      - out/report/report.html
      - out/report/report.md
      - out/report/metrics.json
