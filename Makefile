# nightbake: `make demo` bakes and composes the sample city; `make test` runs the tests.
# Both create the virtual environment .venv on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    := out/sample_city

.PHONY: demo test bench pictures neukolln viewer clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test,cluster]"
	# where PoCL builds no kernel on this CPU (newer than its LLVM), Intel's OpenCL CPU runtime stands in
	$(BIN)/nightbake device --quiet 2>/dev/null || $(BIN)/python -m pip install --quiet -e ".[test,cluster,opencl-intel]"
	$(BIN)/nightbake device
	# the Khronos glTF-Validator for the export tests, where npm exists (they skip without it)
	if command -v npm >/dev/null; then npm install --silent --prefix $(VENV)/node gltf-validator@2.0.0-dev.3.10 || true; fi
	touch $(STAMP)

sample_city/scene.toml: nightbake/sources/samplecity.py nightbake/photometry/write.py | $(STAMP)
	$(BIN)/nightbake sample-city sample_city

demo: $(STAMP) sample_city/scene.toml
	$(BIN)/nightbake run sample_city --out $(OUT)
	$(BIN)/nightbake compose sample_city --out $(OUT) --camera sample_city/cameras/street.json --aerial-only
	$(BIN)/nightbake export sample_city --out $(OUT) --format html --format geotiff  # html: the glb and its page
	$(BIN)/nightbake report sample_city --out $(OUT)
	@echo "views: $(OUT)/views/, exports: $(OUT)/export/, EN 13201 report: $(OUT)/report/report.html"

test: $(STAMP)
	$(BIN)/python -m pytest

# every figure of the README's speed sections: the trade on the sample city, growth, benchmarks
bench: $(STAMP) sample_city/scene.toml
	$(BIN)/python -m pip install --quiet embreex  # the baseline the trace benchmark measures against
	$(BIN)/nightbake bench sample_city --out $(OUT)/bench
	cp $(OUT)/bench/trade.png $(OUT)/bench/aerial_error.png sample_city/pictures/
	$(BIN)/nightbake bench direct
	$(BIN)/nightbake bench rays
	$(BIN)/nightbake bench growth
	$(BIN)/nightbake bench bake
	$(BIN)/nightbake bench trace
	$(BIN)/nightbake bench compose

# the README's pictures, from the views `make demo` composed
pictures: demo
	mkdir -p sample_city/pictures
	$(BIN)/nightbake compose sample_city --out $(OUT)-photons --camera sample_city/cameras/crossing.json \
	  --set photons.direct=photons
	cp $(OUT)-photons/views/crossing.png $(OUT)/views/crossing-photons.png
	$(BIN)/nightbake render-glb $(OUT)/export/city.glb --camera sample_city/cameras/aerial.json \
	  --out $(OUT)/views/aerial-glb.png
	for v in aerial aerial-glb street street-L crossing crossing-photons; do \
	  $(BIN)/oiiotool --nosoftwareattrib $(OUT)/views/$$v.png --resize 960x540 --compression jpeg:88 \
	    -o sample_city/pictures/$$v.jpg; \
	done

# the browser view's script, committed: three.js and nightbake/exports/web/viewer.js bundled (needs npm)
viewer: $(STAMP)
	npm install --silent --prefix $(VENV)/web three@0.187.0 esbuild@0.28.2
	NODE_PATH=$(VENV)/web/node_modules $(VENV)/web/node_modules/.bin/esbuild nightbake/exports/web/viewer.js \
	  --bundle --minify --format=iife --global-name=nightbakeViewer --legal-comments=eof \
	  --outfile=nightbake/exports/web/nightbake-viewer.js

# the README's Neukölln picture, from the OpenStreetMap extract in ../shared/data
neukolln: $(STAMP)
	$(BIN)/nightbake import-osm ../shared/data/osm/neukolln.osm --out out/neukolln-scene
	$(BIN)/nightbake run out/neukolln-scene --out out/neukolln
	$(BIN)/oiiotool --nosoftwareattrib out/neukolln/views/aerial.png --resize 960x540 --compression jpeg:88 \
	  -o sample_city/pictures/neukolln-aerial.jpg
	$(BIN)/nightbake report out/neukolln-scene --out out/neukolln
	cp out/neukolln/report/roads/108.png sample_city/pictures/neukolln-road.png

clean:
	rm -rf out .pytest_cache
	find sample_city -mindepth 1 -maxdepth 1 ! -name README.md ! -name pictures -exec rm -rf {} +
