site_name: exotwin
site_description: Digital twin of a closed-chain hand exoskeleton and the planning tool therapists use with it
repo_name: exotwin
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  font: false            # no web fonts: the site builds and reads fully offline
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
plugins:
  - search
  - offline
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            docstring_options:
              warn_missing_types: false
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - The model:
      - The closed-chain problem: model/closed-chains.md
      - Closure spec reference: model/closure-spec.md
      - Reduced dynamics: model/reduced-dynamics.md
      - Verification: model/verification.md
      - Departures from the published method: model/departures.md
      - Literature behind the patient priors: model/literature.md
  - For therapists:
      - Planning a session: therapists/workflow.md
      - The page in detail: therapists/page.md
      - What the warnings mean: therapists/warnings.md
      - Priors and measurements: therapists/priors.md
      - The patient's course: therapists/course.md
  - For operators:
      - Install and run: operators/install.md
      - Configuration: operators/configuration.md
      - Service, API and security: operators/service.md
      - Database, backups, upgrades: operators/database.md
      - Deployment: operators/deployment.md
      - ROS 2 bridge: operators/ros2.md
  - For developers:
      - Architecture: developers/architecture.md
      - Using the twin from Python: developers/library.md
      - Patient profiles: developers/patients.md
      - Identification, inverse planning, uncertainty: developers/analysis.md
      - Extending the twin: developers/extending.md
      - Compiled stages: developers/compiled-stages.md
      - The twin's API contract: developers/twin-api.md
      - Tests and benchmarks: developers/tests.md
      - Benchmark tables: developers/benchmarks.md
  - API reference:
      - twin: reference/twin.md
      - twin.analysis: reference/analysis.md
      - patients: reference/patients.md
      - app.course and app.session_records: reference/course.md
