"""Open an HTML file in Qt WebEngine (Chromium) without a display and report on it.

    python tests/qt_browser.py PAGE.html SCREENSHOT.png

Prints one JSON line: the console messages at error level, every <img>'s [complete,
naturalWidth], and whether the page loaded. Used by tests/test_fit.py in a subprocess (a
Qt application owns its process)."""

import json
import os
import sys

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
os.environ.setdefault("QTWEBENGINE_CHROMIUM_FLAGS", "--no-sandbox --disable-gpu")

from PyQt6.QtCore import QTimer, QUrl  # noqa: E402
from PyQt6.QtWebEngineCore import QWebEnginePage  # noqa: E402
from PyQt6.QtWebEngineWidgets import QWebEngineView  # noqa: E402
from PyQt6.QtWidgets import QApplication  # noqa: E402


class Page(QWebEnginePage):
    errors: list = []

    def javaScriptConsoleMessage(self, level, message, line, source):  # noqa: N802 (Qt's name)
        if level == QWebEnginePage.JavaScriptConsoleMessageLevel.ErrorMessageLevel:
            self.errors.append(f"{source}:{line}: {message}")


def main(page_path: str, shot: str) -> None:
    app = QApplication(sys.argv[:1])
    view = QWebEngineView()
    page = Page(view)
    view.setPage(page)
    view.resize(1200, 1600)
    out = {"loaded": False, "images": None, "errors": page.errors}

    def finish(sizes):
        out["images"] = sizes
        view.grab().save(shot)
        print(json.dumps(out))
        app.quit()

    def loaded(ok):
        out["loaded"] = bool(ok)
        # images are data URIs: decoded by now; wait a little for layout anyway
        QTimer.singleShot(500, lambda: page.runJavaScript(
            "Array.from(document.images).map(i => [i.complete, i.naturalWidth])", finish))

    view.loadFinished.connect(loaded)
    view.load(QUrl.fromLocalFile(os.path.abspath(page_path)))
    view.show()
    QTimer.singleShot(60000, app.quit)  # never hang a test run
    app.exec()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
